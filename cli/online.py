"""The service's commands: serve, api, worker, replay, export, demo.

Each imports the service (or the replay client) only when it runs, so the
pipeline's commands start without FastAPI, SQLAlchemy or zenoh.
"""

from __future__ import annotations

import argparse
import json
import sys
from importlib import resources
from pathlib import Path

from cli import offline
from cli.common import CliError, read_json, write_atomic
from cli.offline import cmd_simulate


def cmd_serve(args: argparse.Namespace) -> int:
    """The service: REST API, zenoh ingest, workers and store (``service.serve``)."""
    from service.serve import Service, run

    overrides: dict = {}
    if args.zenoh_listen is not None:
        overrides["zenoh_listen"] = [args.zenoh_listen]
    settings = _service_settings(args, "quaketag serve", **overrides)
    service = Service(settings, host=args.host, port=args.port)
    return _started(lambda: run(service, announce=_announce))


def _announce(line: str) -> None:
    print(line, flush=True)


def _started(run) -> int:
    """``run()``, its start-up failures (a port taken, a database away) a one-line CliError."""
    import zenoh
    from sqlalchemy.exc import SQLAlchemyError

    try:
        return run()
    except (OSError, RuntimeError, zenoh.ZError, SQLAlchemyError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CliError(f"could not start: {first_line}") from exc


def _service_settings(args: argparse.Namespace, prog: str, **overrides):
    """Settings of ``quaketag serve`` / ``api`` / ``worker``: arguments over ``QUAKETAG_*``
    over defaults; logging set up."""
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
    logging.getLogger("alembic").setLevel(logging.WARNING)  # /readyz asks it every call
    return settings


def cmd_api(args: argparse.Namespace) -> int:
    """REST API and ingest only; ``quaketag worker`` processes assess (``service.serve``)."""
    from service.serve import Service, run

    overrides: dict = {}
    if args.zenoh_listen is not None:
        overrides["zenoh_listen"] = [args.zenoh_listen]
    if args.zenoh_connect is not None:
        overrides["zenoh_connect"] = [args.zenoh_connect]
    settings = _service_settings(args, "quaketag api", **overrides)
    service = Service(
        settings, host=args.host, port=args.port, with_workers=False, with_zenoh=not args.no_zenoh
    )
    return _started(lambda: run(service, announce=_announce, prog="quaketag api"))


def cmd_worker(args: argparse.Namespace) -> int:
    """Detection and assessment of the buildings this process leases (``service.worker``)."""
    from service.worker import WorkerService, run

    if args.chain_processes < 0:
        raise CliError(f"--chain-processes must be 0 or more, got {args.chain_processes}")
    overrides: dict = {}
    if args.name is not None:
        overrides["worker_name"] = args.name
    settings = _service_settings(args, "quaketag worker", **overrides)
    service = WorkerService(settings, chain_processes=args.chain_processes)
    return _started(lambda: run(service, announce=_announce))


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
            upload=args.upload,
            pre_trigger_s=args.pre_trigger_s,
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
        # through `quaketag simulate`'s own parser, so its defaults hold here too
        parser = argparse.ArgumentParser(prog="quaketag")
        offline.add_commands(parser.add_subparsers(dest="command"))
        building = resources.files("clients.sim") / "buildings" / "demo-4story.json"
        cmd_simulate(
            parser.parse_args(
                [
                    "simulate",
                    "--ground-motion",
                    "stochastic:seed=7,pga_g=0.35,duration_s=25",
                    "--building",
                    str(building),
                    "--phones-per-floor",
                    "3",
                    "--seed",
                    "7",
                    "--out",
                    out,
                ]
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
        results = [read_json(path, "result file") for path in args.result]
        buildings = [read_json(path, "building file") for path in args.building_file]
        doc = geojson_from_results(results, buildings)
        body = (json.dumps(doc, indent=2) + "\n").encode("utf-8")
    else:
        if args.building_file:
            raise CliError("--building-file goes with --result")
        body = _fetch_export(args.api or DEFAULT_API, args.format, args.building)
    write_atomic(Path(args.out), body)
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


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The service's sub-commands of ``quaketag``."""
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
    rep.add_argument(
        "--upload",
        choices=("stream", "triggered"),
        default="stream",
        help="stream: every sample; triggered: each phone's noise window, then only the data "
        "around its own STA/LTA trigger (CONTRACT §7)",
    )
    rep.add_argument(
        "--pre-trigger-s",
        type=float,
        default=2.0,
        metavar="S",
        help="with --upload triggered: seconds of ring buffer before each phone's trigger "
        "(0-10, default 2)",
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
