"""``quaketag serve``: the REST API, the zenoh ingest, the workers and the store in one process.

:class:`Service` composes, in this order:

1. the database migrated to the head (:func:`service.migrations.upgrade`);
2. the chain's process pool (``spawn``, one torch thread per process,
   :func:`service.workers.assessment.pool_init`; ``chain_processes=0`` runs the
   chain in the workers' job thread instead) and the :class:`~service.workers.Workers`;
3. the FastAPI app (:func:`service.api.app.create_app`) with the workers as
   its ingest listener;
4. the zenoh session, a peer listening on ``settings.zenoh_listen`` with
   multicast scouting as ``settings.zenoh_multicast_scouting`` (off by
   default), whose :class:`~service.transport.base.Ingestor` calls the same
   store functions and the same listener list as the HTTP routes;
5. uvicorn, in a thread of its own, on a socket bound before it starts (so
   port 0 picks a free port and the address is known).

:meth:`Service.stop` undoes it in reverse: uvicorn stops accepting and
finishes its requests, the zenoh subscribers are undeclared and their
threads finish the sample in hand, the workers handle what is queued and the
assessment in progress, the pool and the engine are closed. :func:`run` does
that on SIGINT or SIGTERM and returns 0; until then it keeps glibc's malloc from
holding freed memory (:class:`MallocTrim`), so the RSS follows what the service holds.
"""

from __future__ import annotations

import gc
import logging
import multiprocessing
import signal
import socket
import threading
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from typing import Any

from protocol.zenoh_sender import zenoh_config
from service import migrations
from service.api.app import create_app
from service.settings import Settings
from service.store.db import make_engine, make_sessionmaker
from service.transport.base import Ingestor
from service.transport.zenoh_transport import ZenohTransport
from service.workers.assessment import pool_init, warm_up
from service.workers.building import WorkerConfig
from service.workers.manager import Workers

log = logging.getLogger(__name__)

STARTUP_TIMEOUT_S = 30.0

MALLOC_MMAP_THRESHOLD_BYTES = 32 << 10
"""glibc's malloc serves blocks of this size and larger from their own ``mmap``, unmapped
when freed (:class:`MallocTrim`). Below zenoh's receive buffers (48 KiB over this
machine's loopback, up to 64 KiB), which must come and go with their samples."""
MALLOC_TRIM_THRESHOLD_BYTES = 4 << 20
"""Free memory at the top of a malloc heap beyond this is returned to the OS at once."""
MALLOC_TRIM_EVERY_S = 5.0
"""Interval of ``malloc_trim``, which returns the free pages inside the heaps too."""
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc <malloc.h>


class MallocTrim:
    """Keep the process's RSS to what it holds, on glibc (elsewhere it does nothing).

    The ingest threads allocate and free a batch's chunks, frames and statements every
    batch (up to 4,096 chunks at once after a stall). glibc keeps what they free in the
    threads' arenas, resident, and raises its mmap and trim thresholds to the largest
    block freed so far (up to 32 and 64 MiB). :meth:`fix_thresholds` sets both
    thresholds once (which turns the raising off), so a block of
    :data:`MALLOC_MMAP_THRESHOLD_BYTES` or more goes back to the OS when freed;
    :meth:`maybe_trim`, called from the serve's idle loop, runs ``malloc_trim(0)`` every
    :data:`MALLOC_TRIM_EVERY_S`, which also returns the free pages between live blocks
    (a few milliseconds each time).

    The blocks that made the RSS swing are zenoh's: its receive task reads every batch
    that arrives into a zeroed buffer of the link's MTU (zenoh rounds 64 KiB down to the
    socket's MSS: 48 KiB over this machine's loopback, just under 64 KiB on Ethernet), and a
    sample's payload is a zero-copy slice of it, so each buffer lives until the last
    sample read from it is dropped; a phone's batch is one 4 kB chunk, so a thousand
    phones' second is up to a thousand buffers. Taken from the zenoh threads' arenas
    (below the old 1 MiB threshold), each was resident in full once reused (calloc
    zeroes it), and after their samples were handled 20-25 MiB of them lay free in
    those arenas until the next trim: the 20-30 MiB sawtooth of ``bench.soak`` zenoh
    1000 phones (issue 7; ``malloc_info`` and ``smaps`` per arena). Mapped on their own
    only the pages a batch fills are resident, and they are unmapped with the last
    sample. The price: numpy's temporaries of 32 KiB .. 1 MiB (the detector's) are
    mapped and unmapped too.
    """

    def __init__(self, clock=time.monotonic) -> None:
        import ctypes

        self.clock = clock
        self.last_s = -float("inf")
        try:
            self.libc = ctypes.CDLL(None)
            self.libc.gnu_get_libc_version  # noqa: B018 - present in glibc only
        except (OSError, AttributeError):
            self.libc = None

    def fix_thresholds(self) -> bool:
        """Set both thresholds; False where this is not glibc."""
        if self.libc is None:
            return False
        return bool(
            self.libc.mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD_BYTES)
            and self.libc.mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD_BYTES)
        )

    def maybe_trim(self) -> bool:
        """``malloc_trim(0)`` if the last one is :data:`MALLOC_TRIM_EVERY_S` old; whether it ran."""
        now = self.clock()
        if self.libc is None or now - self.last_s < MALLOC_TRIM_EVERY_S:
            return False
        self.libc.malloc_trim(0)
        self.last_s = now
        return True


class _Lifecycle:
    """What every long-running part shares: its chain pool and engine are released last,
    and it is a context manager (``with Service(...) as svc``). Subclasses set ``_pool``
    and ``engine`` and implement ``start`` and ``stop``."""

    _pool: Any = None
    engine: Any = None

    def _release_pool_and_engine(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self.engine is not None:
            self.engine.dispose()
            self.engine = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *_exc: Any) -> None:
        self.stop()


class Service(_Lifecycle):
    """One running quaketag service (module docstring); a context manager."""

    def __init__(
        self,
        settings: Settings,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        chain_processes: int = 1,
        worker_config: WorkerConfig | None = None,
        log_level: str = "warning",
        with_workers: bool = True,
        with_zenoh: bool = True,
    ) -> None:
        self.settings = settings
        self.host = host
        self.port = port
        self.chain_processes = chain_processes
        self.worker_config = worker_config or WorkerConfig.from_settings(settings)
        self.log_level = log_level
        self.with_workers = with_workers
        """False: ``quaketag api``, which only stores (``quaketag worker`` processes assess)."""
        self.with_zenoh = with_zenoh
        self.engine = None
        self.workers: Workers | None = None
        self.zenoh: ZenohTransport | None = None
        self.ingestor: Ingestor | None = None
        self.app = None
        self._pool: Executor | None = None
        self._server = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> Service:
        import uvicorn

        try:
            migrations.upgrade(self.settings.database_url)
            log.info("database at schema revision %s", migrations.head_revision())
            self.engine = make_engine(self.settings.database_url)
            sessions = make_sessionmaker(self.engine)
            if self.with_workers and self.chain_processes > 0:
                self._pool = ProcessPoolExecutor(
                    max_workers=self.chain_processes,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=pool_init,
                )
                self._pool.submit(warm_up)  # the first event should not wait for imports
            listeners = []
            if self.with_workers:
                self.workers = Workers(sessions, self.worker_config, chain_executor=self._pool)
                self.workers.start()
                listeners.append(self.workers.on_ingest)
            self.app = create_app(self.settings, engine=self.engine, listeners=listeners)
            self.ingestor = Ingestor(
                sessions,
                self.settings,
                self.app.state.notify_ingest,
                limiter=self.app.state.rate_limiter,
            )
            if self.with_zenoh:
                self.zenoh = ZenohTransport(self.ingestor, service_zenoh_config(self.settings))
                self.zenoh.start()
            # proto IPPROTO_TCP: asyncio sets TCP_NODELAY only on sockets that say TCP, and
            # without it every answer waits ~40 ms for a delayed ACK (Nagle)
            family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
            sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self.host, self.port))
            self.port = sock.getsockname()[1]
            config = uvicorn.Config(
                self.app, log_level=self.log_level, lifespan="on", access_log=False
            )
            self._server = uvicorn.Server(config)
            self._thread = threading.Thread(
                target=self._server.run, kwargs={"sockets": [sock]}, name="uvicorn", daemon=True
            )
            self._thread.start()
            deadline = time.monotonic() + STARTUP_TIMEOUT_S
            while not self._server.started:
                if not self._thread.is_alive() or time.monotonic() > deadline:
                    raise RuntimeError(f"the HTTP server did not start on {self.url}")
                time.sleep(0.02)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop everything that was started, newest first (module docstring)."""
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=15.0)
            self._thread = None
        self._server = None
        if self.zenoh is not None:
            self.zenoh.close()
            self.zenoh = None
        if self.workers is not None:
            self.workers.stop()
        self._release_pool_and_engine()


def run_until_signalled(service, describe, *, announce=print, prog: str) -> int:
    """Start ``service``, announce ``describe()``, run until SIGINT or SIGTERM, stop cleanly.

    ``service`` has ``start()`` and ``stop()`` (a :class:`Service` or a worker service);
    the exit status is 0.
    """
    stop = threading.Event()
    received: list[int] = []

    def on_signal(signum, _frame) -> None:
        received.append(signum)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    malloc = MallocTrim()
    malloc.fix_thresholds()  # before start-up's threads and their arenas
    try:
        service.start()
        # What start-up built (torch, the model, the app, the zenoh session) lives as long
        # as the process: moved out of the collector's generations, it is no longer
        # rescanned by every full collection, which cost 100-150 ms each under ingest
        # load (bench.ingest zenoh 1000x10, quiet machine: 5,876 chunks/s without,
        # 6,376-8,518 in three runs with).
        gc.freeze()
        announce(f"{prog}: {describe()}")
        while not stop.wait(0.5):
            malloc.maybe_trim()
        name = signal.Signals(received[0]).name if received else "stop"
        announce(f"{prog}: {name} received, shutting down")
    finally:
        service.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    announce(f"{prog}: stopped")
    return 0


def run(service: Service, *, announce=print, prog: str = "quaketag serve") -> int:
    """``quaketag serve`` / ``quaketag api``: :func:`run_until_signalled` with its banner."""

    def describe() -> str:
        settings = service.settings
        zenoh_line = (
            f"zenoh listening on {', '.join(settings.zenoh_listen)}"
            + (
                f", connected to {', '.join(settings.zenoh_connect)}"
                if settings.zenoh_connect
                else ""
            )
            + f" (multicast scouting {'on' if settings.zenoh_multicast_scouting else 'off'})"
            if service.with_zenoh
            else "zenoh off"
        )
        return (
            f"REST on {service.url} (OpenAPI {service.url}/docs), {zenoh_line}, "
            f"database {_safe_url(settings.database_url)}"
            + ("" if service.with_workers else "; assessments by `quaketag worker` processes")
        )

    return run_until_signalled(service, describe, announce=announce, prog=prog)


def service_zenoh_config(settings: Settings):
    """The service peer's zenoh config: the file, then the settings as ``insert_json5`` overrides.

    With a config file, endpoints the settings do not set explicitly (env or
    argument) stay the file's; without one the defaults apply
    (listen ``tcp/127.0.0.1:7447``, connect nowhere).
    """
    explicit = settings.model_fields_set
    has_file = settings.zenoh_config_file is not None
    listen = settings.zenoh_listen if not has_file or "zenoh_listen" in explicit else None
    connect = settings.zenoh_connect if not has_file or "zenoh_connect" in explicit else None
    return zenoh_config(
        config_file=settings.zenoh_config_file,
        listen=listen,
        connect=connect,
        multicast_scouting=settings.zenoh_multicast_scouting,
    )


def _safe_url(url: str | None) -> str:
    from sqlalchemy.engine import make_url

    return "?" if url is None else make_url(url).render_as_string(hide_password=True)
