"""The ``quaketag`` command line: one entry point, one sub-command per job.

Sub-commands import their modules lazily so that, for example, the service
starts without the simulator's optional OpenSees dependency installed.
Bad input ends with exit status 2 and one line on stderr naming the problem.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from importlib import resources
from pathlib import Path


class CliError(Exception):
    """A problem with the user's input, reported without a traceback."""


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


def _read_json(path: str, what: str) -> dict:
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
        if not isinstance(doc, dict):
            raise CliError(f"{what} {path} must hold a JSON object")
        return doc
    except OSError as exc:
        raise CliError(f"cannot read {what} {path}: {exc.strerror}") from exc
    except json.JSONDecodeError as exc:
        raise CliError(f"{what} {path} is not valid JSON: {exc}") from exc


def cmd_simulate(args: argparse.Namespace) -> int:
    from clients.sim import scenario
    from pipeline.contract import validate_folder

    motion = _load_motion(args.ground_motion, args.scale)
    building = _read_json(args.building, "building file")
    n_stories = len(building.get("story_heights_m", []))
    if args.phones:
        phones = scenario.parse_phones(args.phones)
    else:
        phones = scenario.default_phones(
            n_stories, args.phones_per_floor, skip_floors=tuple(args.skip_floor)
        )
    result = scenario.simulate_scenario(motion, building, phones, seed=args.seed)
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
    print(f"{args.folder}: {'valid' if report.ok else 'INVALID'} contract v1 folder")
    return 0 if report.ok else 1


def cmd_assess(args: argparse.Namespace) -> int:
    from pipeline.chain import assess_folder

    overrides = _read_json(args.config, "config file") if args.config else None
    result = assess_folder(args.folder, overrides)
    _write_atomic(Path(args.out), json.dumps(result, indent=2) + "\n")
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
    from pipeline.chain import slip_mask_rows
    from pipeline.io import read_recording

    recording = read_recording(args.recording)
    mask = slip_mask_rows(recording, method=args.method)
    rows = [f"{t!r},{int(m)}" for t, m in zip(recording.time_s.tolist(), mask, strict=True)]
    _write_atomic(Path(args.out), "time_s,sliding\n" + "\n".join(rows) + "\n")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from pipeline.calibration import POSITIONS, read_six_positions, six_position_calibration

    recordings = read_six_positions(dict(zip(POSITIONS, args.recordings, strict=True)))
    calibration = six_position_calibration(recordings)
    _write_atomic(Path(args.out), json.dumps(calibration.to_dict(), indent=2) + "\n")
    print(f"scale and bias written to {args.out}")
    return 0


def _write_atomic(path: Path, text: str) -> None:
    """Write via a temporary file and rename, so a failure never leaves half a file."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise CliError(f"cannot write {path}: {exc.strerror}") from exc


def cmd_demo(args: argparse.Namespace) -> int:
    """Simulate the demo building, assess it, and print the estimate beside the truth."""
    from pipeline.chain import assess_folder

    sim_args = argparse.Namespace(
        ground_motion="stochastic:seed=7,pga_g=0.35,duration_s=25",
        scale=1.0,
        building=str(resources.files("clients.sim") / "buildings" / "demo-4story.json"),
        phones=None,
        phones_per_floor=3,
        skip_floor=[],
        seed=7,
        out=args.out,
        quiet=False,
    )
    cmd_simulate(sim_args)
    result = assess_folder(args.out)
    truth = json.loads((Path(args.out) / "truth" / "truth.json").read_text())
    print("\nassessment (quaketag assess) vs truth:")
    print(f"  tag: {result['tag']} (true {truth['tag']})")
    for est, true in zip(result["stories"], truth["stories"], strict=True):
        value = "unknown" if est["peak_idr"] is None else f"{est['peak_idr']:.4f}"
        band = ""
        if "peak_idr_low" in est:
            band = f"  90 % band {est['peak_idr_low']:.4f}-{est['peak_idr_high']:.4f}"
        print(f"  story {est['story']}: {value} (true {true['peak_idr']:.4f}){band}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="quaketag", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="simulate phones in a building; write a contract folder")
    sim.add_argument(
        "--ground-motion",
        required=True,
        help="PEER .AT2 or two-column (time s, accel g) file, or "
        "'stochastic[:seed=K,pga_g=G,duration_s=T]'",
    )
    sim.add_argument("--scale", type=float, default=1.0, help="factor on the ground motion")
    sim.add_argument("--building", required=True, help="building.json (CONTRACT §2)")
    sim.add_argument("--phones-per-floor", type=int, default=3)
    sim.add_argument(
        "--phones",
        help="JSON list (or file) of {floor, model, surface, furniture}; "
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

    val = sub.add_parser("validate", help="check a folder against the data contract v1")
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
    slp.add_argument("--method", default="kcof", help="slip detector (kcof, threshold, edges)")
    slp.set_defaults(func=cmd_slip)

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

    demo = sub.add_parser("demo", help="the main job end to end on the embedded default")
    demo.add_argument("--out", default="demo-out")
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (CliError, ValueError) as exc:
        print(f"quaketag {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
