"""The pipeline's commands, on files only: simulate, validate, assess, slip, train-slip, calibrate.

Each imports what it needs when it runs (the simulator's optional OpenSees,
torch for the LSTM); none imports the service (FastAPI, SQLAlchemy, zenoh). Only the
simulator's light orientation constants (numpy alone) are imported up front, for the
``simulate`` options.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cli.common import CliError, read_json, write_atomic
from clients.sim.orientation import DEFAULT_MAX_TILT_DEG, ORIENTATIONS

SLIP_CLI_METHODS = ("lstm", "kcof", "threshold", "svm", "mlp", "edges")
"""``quaketag slip --method`` choices ('threshold' needs the phone's KCOF, ``--mu-k``)."""


def _load_motion(spec: str, scale: float):
    """``--ground-motion``: a file path, or ``stochastic[:key=value,...]``."""
    from clients.sim import groundmotion
    from pipeline.units import G_TO_M_S2

    if spec.startswith("stochastic"):
        options = {"seed": "0", "pga_g": "0.3", "duration_s": "30"}
        tail = spec.partition(":")[2]
        for item in filter(None, tail.split(",")):
            key, sep, value = item.partition("=")
            if not sep or key not in options:
                raise CliError(
                    f"--ground-motion {spec!r}: options are {sorted(options)} as key=value"
                )
            options[key] = value
        try:
            motion = groundmotion.stochastic_ground_motion(
                duration_s=float(options["duration_s"]),
                pga_m_s2=float(options["pga_g"]) * G_TO_M_S2,
                seed=int(options["seed"]),
            )
        except ValueError as exc:
            raise CliError(f"--ground-motion {spec!r}: {exc}") from exc
    else:
        motion = groundmotion.read_ground_motion(spec)
    if scale <= 0:
        raise CliError(f"--scale must be positive, got {scale}")
    return motion.scaled(scale)


def cmd_simulate(args: argparse.Namespace) -> int:
    from clients.sim import scenario
    from pipeline.contract import validate_folder

    motion = _load_motion(args.ground_motion, args.scale)
    building = read_json(args.building, "building file")
    n_stories = len(building.get("story_heights_m", []))
    if args.phones:
        phones = scenario.parse_phones(args.phones)
    else:
        phones = scenario.default_phones(
            n_stories, args.phones_per_floor, skip_floors=tuple(args.skip_floor)
        )
    motion_y = (
        None if args.ground_motion_y is None else _load_motion(args.ground_motion_y, args.scale)
    )
    result = scenario.simulate_scenario(
        motion,
        building,
        phones,
        seed=args.seed,
        motion_y=motion_y,
        orientation_mode=args.orientation,
        max_tilt_deg=args.max_tilt_deg,
    )
    out = scenario.write_scenario(result, args.out)
    report = validate_folder(out)
    if not report.ok:
        raise CliError(
            "simulator wrote a folder that breaks the contract: " + "; ".join(report.problems)
        )
    if not args.quiet:
        print(scenario.truth_table(result.truth))
        print(f"\nwrote {len(result.phones)} recordings to {out}")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from pipeline.contract import validate_folder

    report = validate_folder(args.folder)
    for warning in report.warnings:
        print(f"warning: {warning}")
    for problem in report.problems:
        print(f"problem: {problem}")
    print(f"{args.folder}: {'valid' if report.ok else 'INVALID'} contract v2 folder")
    return 0 if report.ok else 1


def cmd_assess(args: argparse.Namespace) -> int:
    from pipeline import contract
    from pipeline.chain import assess_folder

    for meta in sorted(Path(args.folder).glob("*.json")):
        if meta.name == contract.BUILDING_FILE or meta.name.endswith(contract.CALIBRATION_SUFFIX):
            continue
        try:
            doc = json.loads(meta.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue  # the reader rejects that phone with the reason
        problems = contract.orientation_problems(doc, meta.name) if isinstance(doc, dict) else []
        if problems:
            raise CliError(problems[0])
    overrides = read_json(args.config, "config file") if args.config else None
    result = assess_folder(args.folder, overrides)
    write_atomic(Path(args.out), json.dumps(result, indent=2) + "\n")
    if not args.quiet:
        print(_result_line(result))
    return 0


def _result_line(result: dict) -> str:
    parts = []
    for story in result["stories"]:
        value = story["peak_idr"]
        parts.append(f"{story['story']}: {'unknown' if value is None else f'{value:.4f}'}")
    return f"{result['building_id']}: {result['tag']} (story peak IDR {', '.join(parts)})"


def cmd_slip(args: argparse.Namespace) -> int:
    from pipeline.io import read_recording
    from pipeline.preprocess import slip_mask_rows

    params = {}
    if args.method == "threshold":
        if args.mu_k is None:
            raise CliError("--method threshold needs --mu-k (the phone's kinetic friction)")
        params["mu_k"] = args.mu_k
    elif args.mu_k is not None:
        raise CliError(f"--mu-k applies to --method threshold only, not {args.method}")
    recording = read_recording(args.recording)
    mask = slip_mask_rows(recording, method=args.method, **params)
    rows = [f"{t!r},{int(m)}" for t, m in zip(recording.time_s.tolist(), mask, strict=True)]
    write_atomic(Path(args.out), "time_s,sliding\n" + "\n".join(rows) + "\n")
    return 0


def cmd_train_slip(args: argparse.Namespace) -> int:
    from pipeline.sliplearn.train import TrainConfig, train_from_folder

    cfg = TrainConfig(epochs=args.epochs, seed=args.seed)
    card = train_from_folder(args.data, Path(args.out), cfg)
    line = f"model written to {args.out} (threshold {card['threshold']})"
    if "test" in card:
        t = card["test"]
        line += (
            f"; held-out test: accuracy {t['active_accuracy']:.3f}, "
            f"slip recall {t['active_recall']:.3f} during shaking"
        )
    print(line)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from pipeline.calibration import POSITIONS, six_position_calibration
    from pipeline.io import read_six_positions

    recordings = read_six_positions(dict(zip(POSITIONS, args.recordings, strict=True)))
    calibration = six_position_calibration(recordings)
    write_atomic(Path(args.out), json.dumps(calibration.to_dict(), indent=2) + "\n")
    print(f"scale and bias written to {args.out}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The pipeline's sub-commands of ``quaketag``."""
    sim = sub.add_parser("simulate", help="simulate phones in a building; write a contract folder")
    sim.add_argument(
        "--ground-motion",
        required=True,
        help="PEER .AT2 or two-column (time s, accel g) file, or "
        "'stochastic[:seed=K,pga_g=G,duration_s=T]'",
    )
    sim.add_argument(
        "--ground-motion-y",
        help="the record's other horizontal component (a PEER pair, e.g. *_000 with *_090), "
        "shaking the building's y frame; default: none, the building moves along x only",
    )
    sim.add_argument(
        "--scale", type=float, default=1.0, help="factor on the ground motion (both components)"
    )
    sim.add_argument(
        "--orientation",
        choices=ORIENTATIONS,
        default="aligned",
        help="aligned (default): phones flat and level, x along the building's x; random: "
        "each at a uniform heading on a surface tilted up to --max-tilt-deg",
    )
    sim.add_argument(
        "--max-tilt-deg",
        type=float,
        default=DEFAULT_MAX_TILT_DEG,
        help=f"largest surface tilt with --orientation random (default {DEFAULT_MAX_TILT_DEG})",
    )
    sim.add_argument("--building", required=True, help="building.json (CONTRACT §2)")
    sim.add_argument("--phones-per-floor", type=int, default=3)
    sim.add_argument(
        "--phones",
        help="JSON list (or file) of {floor, model, surface, furniture, position_m, mount}; "
        "overrides --phones-per-floor",
    )
    sim.add_argument(
        "--skip-floor",
        type=int,
        action="append",
        default=[],
        help="leave this floor without phones (repeatable)",
    )
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--out", required=True, help="output folder")
    sim.add_argument("--quiet", action="store_true", help="do not print the truth table")
    sim.set_defaults(func=cmd_simulate)

    val = sub.add_parser("validate", help="check a folder against the data contract v2")
    val.add_argument("folder")
    val.set_defaults(func=cmd_validate)

    ass = sub.add_parser("assess", help="story drifts and a tag for a contract folder")
    ass.add_argument("folder")
    ass.add_argument("--out", required=True, help="result JSON (CONTRACT §3 plus provenance)")
    ass.add_argument("--config", help="JSON of chain parameter overrides, by step name")
    ass.add_argument("--quiet", action="store_true")
    ass.set_defaults(func=cmd_assess)

    slp = sub.add_parser("slip", help="per-row slip mask of one recording (CONTRACT §6)")
    slp.add_argument("recording", help="<stem>.csv with <stem>.json beside it")
    slp.add_argument("--out", required=True, help="mask CSV: time_s,sliding")
    slp.add_argument(
        "--method",
        default="lstm",
        choices=SLIP_CLI_METHODS,
        help="slip detector: the shipped LSTM (default, seed §4.3.7), the KCOF method "
        "(seed §3.6.3), a threshold at a known KCOF (--mu-k; seed §3.7), the SVM or MLP "
        "(seed §4.3.7) or the wavelet-edge method (seed §3.6.1)",
    )
    slp.add_argument("--mu-k", type=float, help="the phone's KCOF, for --method threshold")
    slp.set_defaults(func=cmd_slip)

    trn = sub.add_parser("train-slip", help="train the stick/slip LSTM on simulated folders")
    trn.add_argument("--data", required=True, help="folder of `quaketag simulate` outputs")
    trn.add_argument("--out", required=True, help="model file (.pt); its card goes beside it")
    trn.add_argument("--epochs", type=int, default=12)
    trn.add_argument("--seed", type=int, default=0)
    trn.set_defaults(func=cmd_train_slip)

    cal = sub.add_parser("calibrate", help="six-position calibration (seed §3.3.1)")
    cal.add_argument(
        "recordings",
        nargs=6,
        metavar="RECORDING",
        help="six still recordings in the order x_up x_down y_up y_down z_up z_down "
        "(axis pointing up: it reads +g)",
    )
    cal.add_argument("--out", required=True, help="calibration JSON")
    cal.set_defaults(func=cmd_calibrate)
