"""Bench of the ingest stages alone: microseconds of one core per 1-s chunk, in one process.

``bench.ingest`` measures the whole service under load, where the sender, the
zenoh threads, the checking and committing threads and the workers share 2
cores; its rate moves by a third from one run to the next. This bench takes
the stages apart, with nothing else running in the process:

1. ``decode_frame``: :func:`protocol.wire.decode_frame` of each zenoh payload, one by one;
2. ``decode_many``: :func:`protocol.wire.decode_many` of the same payloads together (what
   the zenoh ingest does);
3. ``check_many``: :meth:`service.transport.Ingestor.check_many`, every check of a zenoh
   batch (the token query, key, token, frame, stamps, the payload hash) on batches of
   :data:`service.transport.zenoh_transport.CHANNEL_CAPACITY` messages;
4. ``store_checked``: :meth:`~service.transport.Ingestor.store_checked` of those batches
   into a fresh store (SQLite in a temporary folder, or ``--database-url``): the
   existence query, the INSERTs and the commit (with its fsync and, on SQLite, the WAL
   checkpoint it triggers).

``--phones`` phones (10 floors, 50 to a building) send ``--seconds`` chunks of 200
samples each (:func:`bench.ingest.chunks_of`), in seq order as a zenoh batch holds them.
Each figure is the best of ``--repeat`` passes (``--store-passes`` on the stage that
stores: every pass needs new seqs), per chunk. The inputs are moved out of the garbage
collector's generations first, as the serve does with what its start-up built.

Run: ``.venv/bin/python -m bench.ingest_stages``; results are merged into
bench/results/ingest_stages.json under the database's name and ingest_stages.md is
rewritten.
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from bench.ingest import (
    building_doc,
    chunks_of,
    describe_machine,
    device_doc,
    machine_text,
    phones_of,
    store_url,
)
from bench.paths import RESULTS_DIR, save_run

STAGES = ("decode_frame", "decode_many", "check_many", "store_checked")


def _best_us(fn: Callable[[], object], n_chunks: int, repeat: int) -> float:
    """Best of ``repeat`` calls of ``fn``, microseconds per chunk."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best / n_chunks


def run(args: argparse.Namespace) -> dict:
    from protocol import wire
    from protocol.keys import device_key
    from service import migrations
    from service.settings import Settings
    from service.store.buildings import register_building
    from service.store.db import make_engine, make_sessionmaker, session_scope
    from service.store.devices import register_device
    from service.store.transactions import unit_of_work
    from service.transport import Ingestor
    from service.transport.zenoh_transport import CHANNEL_CAPACITY

    phones = phones_of(args.phones, 50)
    t0_ns = time.time_ns() - (args.seconds * args.store_passes + 5) * 1_000_000_000
    with tempfile.TemporaryDirectory(prefix="bench-stages-") as tmp, store_url(args, tmp) as url:
        migrations.upgrade(url)
        engine = make_engine(url)
        sessions = make_sessionmaker(engine)
        tokens = {}
        with session_scope(sessions) as session, unit_of_work(session):
            for building_id in sorted({p.building_id for p in phones}):
                register_building(session, building_doc(building_id))
            for phone in phones:
                _, tokens[phone.device_id], _ = register_device(session, device_doc(phone))
        # every pass of the storing stages needs seqs of its own: the phones' chunks of
        # store_passes x seconds, pass p holding seconds p*seconds ... (p+1)*seconds - 1
        frames = {
            p.device_id: chunks_of(i, p.device_id, args.seconds * args.store_passes, t0_ns)
            for i, p in enumerate(phones)
        }
        passes = []
        for k in range(args.store_passes):
            batch = [
                (
                    device_key(p.building_id, p.floor, p.device_id, "chunk"),
                    wire.encode_frame(frames[p.device_id][s]),
                    tokens[p.device_id],
                )
                for s in range(k * args.seconds, (k + 1) * args.seconds)
                for p in phones
            ]
            passes.append(
                [batch[i : i + CHANNEL_CAPACITY] for i in range(0, len(batch), CHANNEL_CAPACITY)]
            )
        n = args.phones * args.seconds
        payloads = [m[1] for part in passes[0] for m in part]
        del frames
        # as `quaketag serve` freezes what start-up built (service.serve): the inputs held
        # here would otherwise be rescanned by every full collection the stages set off
        gc.collect()
        gc.freeze()
        ingestor = Ingestor(sessions, Settings())
        result = {
            "decode_frame": _best_us(
                lambda: [wire.decode_frame(b) for b in payloads], n, args.repeat
            ),
            "decode_many": _best_us(lambda: wire.decode_many(payloads), n, args.repeat),
            "check_many": _best_us(
                lambda: [ingestor.check_many(part) for part in passes[0]], n, args.repeat
            ),
        }
        checked = iter([[ingestor.check_many(part) for part in p] for p in passes])
        result["store_checked"] = _best_us(
            lambda: [ingestor.store_checked(b) for b in next(checked)], n, args.store_passes
        )
        stored = dict(ingestor.counts)
        engine.dispose()
    if stored.get("stored") != n * args.store_passes:
        raise RuntimeError(f"expected {n * args.store_passes} chunks stored, counted {stored}")
    database = "postgresql" if args.database_url else "sqlite"
    return {
        "label": database,
        "database": database,
        "phones": args.phones,
        "seconds": args.seconds,
        "batch_messages": CHANNEL_CAPACITY,
        "repeat": args.repeat,
        "store_passes": args.store_passes,
        "us_per_chunk": {k: round(v, 2) for k, v in result.items()},
        "machine": describe_machine(),
    }


def markdown(runs: dict) -> str:
    lines = [
        "# Ingest stages alone: us of one core per 1-s chunk",
        "",
        "Command: `.venv/bin/python -m bench.ingest_stages [--database-url URL]` (module "
        "docstring of `bench/ingest_stages.py`). One process, nothing else in it: the cost "
        "of each stage of the zenoh ingest per chunk of 200 samples, best of the passes. "
        "`bench.ingest` measures the service under load, where these stages share 2 cores "
        "with the sender, zenoh's threads and the workers.",
        "",
        "| database | phones x s | " + " | ".join(STAGES) + " |",
        "|---|---|" + "---|" * len(STAGES),
    ]
    for key in sorted(runs):
        r = runs[key]
        cells = " | ".join(f"{r['us_per_chunk'][s]:.1f}" for s in STAGES)
        lines.append(f"| {key} | {r['phones']} x {r['seconds']} | {cells} |")
    lines += ["", "Machines:", ""]
    lines += [f"- {key}: {machine_text(runs[key]['machine'])}" for key in sorted(runs)]
    lines.append("")
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phones", type=int, default=1000)
    ap.add_argument("--seconds", type=int, default=12, help="chunks per phone and pass")
    ap.add_argument("--repeat", type=int, default=5, help="passes of the stages that only read")
    ap.add_argument("--store-passes", type=int, default=3, help="passes of store_checked")
    ap.add_argument("--database-url", help="SQLAlchemy URL (default: SQLite in a temp folder)")
    ap.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    ap.add_argument("--no-save", action="store_true", help="print only; write no results")
    args = ap.parse_args(argv)
    if min(args.phones, args.seconds, args.repeat, args.store_passes) < 1:
        ap.error("--phones, --seconds, --repeat and --store-passes must be >= 1")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    doc = run(args)
    if not args.no_save:
        save_run(args.out_dir, "ingest_stages", doc, markdown)
    print(
        "ingest_stages "
        + " ".join(f"{k}={v:.1f}us" for k, v in doc["us_per_chunk"].items())
        + f" ({doc['database']}, {doc['phones']} x {doc['seconds']} chunks)"
    )


if __name__ == "__main__":
    main()
