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

SLIP_CLI_METHODS = ("lstm", "kcof", "threshold", "svm", "mlp", "edges")
"""``quaketag slip --method`` choices ('threshold' needs the phone's KCOF, ``--mu-k``)."""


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
    _write_atomic(Path(args.out), "time_s,sliding\n" + "\n".join(rows) + "\n")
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


def cmd_serve(args: argparse.Namespace) -> int:
    """The service: REST API, zenoh ingest, workers and store (``service.serve``)."""
    import logging

    import zenoh
    from sqlalchemy.exc import SQLAlchemyError

    from service.serve import Service, run
    from service.settings import DEV_ADMIN_KEY, Settings, with_dev_admin_key

    overrides: dict = {}
    if args.data_dir is not None:
        overrides["data_dir"] = Path(args.data_dir)
    if args.database_url is not None:
        overrides["database_url"] = args.database_url
    if args.zenoh_listen is not None:
        overrides["zenoh_listen"] = [args.zenoh_listen]
    settings, dev_key = with_dev_admin_key(Settings(**overrides))
    if dev_key:
        print(
            f"quaketag serve: QUAKETAG_ADMIN_KEY is not set; registration uses the development "
            f"admin key {DEV_ADMIN_KEY!r} (set QUAKETAG_ADMIN_KEY outside development)",
            flush=True,
        )
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("alembic").setLevel(logging.WARNING)  # /readyz asks it every call
    service = Service(settings, host=args.host, port=args.port)
    try:
        return run(service, announce=lambda line: print(line, flush=True))
    except (OSError, RuntimeError, zenoh.ZError, SQLAlchemyError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CliError(f"could not start: {first_line}") from exc


def _scale_out_settings(args: argparse.Namespace, prog: str, **overrides):
    """Settings of ``quaketag api`` / ``worker``: arguments over ``QUAKETAG_*`` over defaults."""
    from service.settings import DEV_ADMIN_KEY, Settings, with_dev_admin_key

    if args.data_dir is not None:
        overrides["data_dir"] = Path(args.data_dir)
    if args.database_url is not None:
        overrides["database_url"] = args.database_url
    settings, dev_key = with_dev_admin_key(Settings(**overrides))
    if dev_key:
        print(
            f"{prog}: QUAKETAG_ADMIN_KEY is not set; registration uses the development "
            f"admin key {DEV_ADMIN_KEY!r} (set QUAKETAG_ADMIN_KEY outside development)",
            flush=True,
        )
    import logging

    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("alembic").setLevel(logging.WARNING)
    return settings


def cmd_api(args: argparse.Namespace) -> int:
    """REST API and ingest only; ``quaketag worker`` processes assess (``service.serve``)."""
    import zenoh
    from sqlalchemy.exc import SQLAlchemyError

    from service.serve import Service, run

    overrides: dict = {}
    if args.zenoh_listen is not None:
        overrides["zenoh_listen"] = [args.zenoh_listen]
    if args.zenoh_connect is not None:
        overrides["zenoh_connect"] = [args.zenoh_connect]
    settings = _scale_out_settings(args, "quaketag api", **overrides)
    service = Service(
        settings, host=args.host, port=args.port, with_workers=False, with_zenoh=not args.no_zenoh
    )
    try:
        return run(service, announce=lambda line: print(line, flush=True), prog="quaketag api")
    except (OSError, RuntimeError, zenoh.ZError, SQLAlchemyError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CliError(f"could not start: {first_line}") from exc


def cmd_worker(args: argparse.Namespace) -> int:
    """Detection and assessment of the buildings this process leases (``service.worker``)."""
    from sqlalchemy.exc import SQLAlchemyError

    from service.worker import WorkerService, run

    if args.chain_processes < 0:
        raise CliError(f"--chain-processes must be 0 or more, got {args.chain_processes}")
    overrides: dict = {}
    if args.name is not None:
        overrides["worker_name"] = args.name
    settings = _scale_out_settings(args, "quaketag worker", **overrides)
    service = WorkerService(settings, chain_processes=args.chain_processes)
    try:
        return run(service, announce=lambda line: print(line, flush=True))
    except (OSError, RuntimeError, SQLAlchemyError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CliError(f"could not start: {first_line}") from exc


def cmd_replay(args: argparse.Namespace) -> int:
    """Replay a contract folder into a running service (``clients.replay``)."""
    import os

    from clients.replay import ReplayError, replay
    from service.settings import DEV_ADMIN_KEY

    admin_key = args.admin_key or os.environ.get("QUAKETAG_ADMIN_KEY") or DEV_ADMIN_KEY
    try:
        report = replay(
            args.folder,
            transport=args.transport,
            api=args.api,
            admin_key=admin_key,
            zenoh_connect=args.zenoh_connect,
            speed=args.speed,
            log=lambda line: print(f"quaketag replay: {line}", file=sys.stderr),
        )
    except ReplayError as exc:
        print(f"quaketag replay: {exc}", file=sys.stderr)
        return 1
    print(report.line())
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Simulate the demo building, serve, replay it over zenoh, print the REST result vs truth."""
    from service.demo import run_demo

    def simulate(out: str) -> None:
        cmd_simulate(
            argparse.Namespace(
                ground_motion="stochastic:seed=7,pga_g=0.35,duration_s=25",
                scale=1.0,
                building=str(resources.files("clients.sim") / "buildings" / "demo-4story.json"),
                phones=None,
                phones_per_floor=3,
                skip_floor=[],
                seed=7,
                out=out,
                quiet=False,
            )
        )

    try:
        return run_demo(Path(args.out), simulate)
    except RuntimeError as exc:
        raise CliError(str(exc)) from exc


EXPORT_PATHS = {
    "geojson": "/v1/exports/assessments.geojson",
    "quakeml": "/v1/exports/events.quakeml",
    "mseed": "/v1/buildings/{building}/export.mseed",
    "stationxml": "/v1/buildings/{building}/export.stationxml",
}
"""``quaketag export`` formats and the REST path each is fetched from."""

DEFAULT_API = "http://127.0.0.1:8000"


def cmd_export(args: argparse.Namespace) -> int:
    """GeoJSON, QuakeML, miniSEED or StationXML from a service, or GeoJSON from result files."""
    if args.result:
        from service.exports import geojson_from_results

        if args.format != "geojson":
            raise CliError(f"--result makes geojson only, not {args.format}; use --api")
        if args.api is not None or args.building is not None:
            raise CliError("--result reads files; it takes no --api or --building")
        results = [_read_json(path, "result file") for path in args.result]
        buildings = [_read_json(path, "building file") for path in args.building_file]
        doc = geojson_from_results(results, buildings)
        body = (json.dumps(doc, indent=2) + "\n").encode("utf-8")
    else:
        if args.building_file:
            raise CliError("--building-file goes with --result")
        body = _fetch_export(args.api or DEFAULT_API, args.format, args.building)
    _write_atomic_bytes(Path(args.out), body)
    print(f"{args.format} written to {args.out} ({len(body)} bytes)")
    return 0


def _fetch_export(api: str, fmt: str, building: str | None) -> bytes:
    from urllib.parse import quote

    import httpx

    path, params = EXPORT_PATHS[fmt], {}
    if "{building}" in path:
        if not building:
            raise CliError(f"export {fmt} needs --building ID")
        path = path.format(building=quote(building, safe=""))
    elif building:
        if fmt != "quakeml":
            raise CliError(f"export {fmt} covers every building; it takes no --building")
        params["building_id"] = building
    url = api.rstrip("/") + path
    try:
        response = httpx.get(url, params=params, timeout=60.0)
    except (httpx.HTTPError, httpx.InvalidURL) as exc:
        raise CliError(f"cannot reach {url}: {exc}") from exc
    if response.status_code != 200:
        try:
            detail = response.json().get("detail")
        except (ValueError, AttributeError):
            detail = response.text[:200]
        raise CliError(f"{url} answered {response.status_code}: {' '.join(str(detail).split())}")
    return response.content


def _write_atomic_bytes(path: Path, body: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(body)
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise CliError(f"cannot write {path}: {exc.strerror}") from exc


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

    srv = sub.add_parser("serve", help="REST API, zenoh ingest, workers and store in one process")
    srv.add_argument("--host", default="127.0.0.1", help="HTTP address (default 127.0.0.1)")
    srv.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000; 0: any)")
    srv.add_argument(
        "--zenoh-listen",
        metavar="ENDPOINT",
        help="zenoh listen endpoint (default tcp/127.0.0.1:7447, or QUAKETAG_ZENOH_LISTEN)",
    )
    srv.add_argument(
        "--database-url",
        metavar="URL",
        help="SQLAlchemy URL (default SQLite under --data-dir; postgresql+psycopg://...)",
    )
    srv.add_argument(
        "--data-dir", metavar="DIR", help="folder of the SQLite database (default quaketag-data)"
    )
    srv.set_defaults(func=cmd_serve)

    api = sub.add_parser(
        "api", help="REST API and ingest (HTTP, zenoh) only; `quaketag worker` assesses"
    )
    api.add_argument("--host", default="127.0.0.1", help="HTTP address (default 127.0.0.1)")
    api.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000; 0: any)")
    api.add_argument(
        "--zenoh-listen", metavar="ENDPOINT", help="zenoh listen endpoint (QUAKETAG_ZENOH_LISTEN)"
    )
    api.add_argument(
        "--zenoh-connect",
        metavar="ENDPOINT",
        help="zenoh router to connect to (QUAKETAG_ZENOH_CONNECT), e.g. tcp/zenoh:7447",
    )
    api.add_argument("--no-zenoh", action="store_true", help="HTTP ingest only")
    api.add_argument("--database-url", metavar="URL", help="SQLAlchemy URL")
    api.add_argument("--data-dir", metavar="DIR", help="folder of the SQLite database")
    api.set_defaults(func=cmd_api)

    wrk = sub.add_parser(
        "worker", help="detection and assessment of the buildings this process leases"
    )
    wrk.add_argument("--name", help="lease owner name (default QUAKETAG_WORKER_NAME, host-pid)")
    wrk.add_argument(
        "--chain-processes",
        type=int,
        default=1,
        help="processes for the assessment chain (default 1; 0: in the worker's job thread)",
    )
    wrk.add_argument("--database-url", metavar="URL", help="SQLAlchemy URL (shared with the api)")
    wrk.add_argument("--data-dir", metavar="DIR", help="folder of the SQLite database")
    wrk.set_defaults(func=cmd_worker)

    rep = sub.add_parser("replay", help="replay a contract folder into a running service")
    rep.add_argument("folder", metavar="DIR")
    rep.add_argument("--transport", choices=("zenoh", "http"), default="zenoh")
    rep.add_argument("--api", default="http://127.0.0.1:8000", help="the service's REST URL")
    rep.add_argument(
        "--zenoh-connect",
        metavar="ENDPOINT",
        default="tcp/127.0.0.1:7447",
        help="the service's zenoh endpoint (default tcp/127.0.0.1:7447)",
    )
    rep.add_argument(
        "--admin-key", help="admin key for registration (default QUAKETAG_ADMIN_KEY, else dev key)"
    )
    rep.add_argument(
        "--speed",
        choices=("1", "max"),
        default="max",
        help="1: paced by the recording's clock; max: as fast as the service takes it",
    )
    rep.set_defaults(func=cmd_replay)

    exp = sub.add_parser(
        "export", help="GeoJSON, QuakeML, miniSEED or StationXML from a service (or results)"
    )
    exp.add_argument("format", choices=sorted(EXPORT_PATHS))
    exp.add_argument("--api", help=f"the service's REST URL (default {DEFAULT_API})")
    exp.add_argument(
        "--building", metavar="ID", help="the building (mseed, stationxml; quakeml: filter)"
    )
    exp.add_argument(
        "--result",
        action="append",
        default=[],
        metavar="FILE",
        help="geojson from `quaketag assess` result files instead of a service (repeatable)",
    )
    exp.add_argument(
        "--building-file",
        action="append",
        default=[],
        metavar="FILE",
        help="building.json of a --result, for its location (repeatable)",
    )
    exp.add_argument("--out", required=True, help="output file")
    exp.set_defaults(func=cmd_export)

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
