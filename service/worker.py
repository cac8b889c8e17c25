"""``quaketag worker``: detection and assessment for the buildings this process leases.

The worker reads newly committed chunks from the database (it subscribes to
nothing: the API processes, ``quaketag api``, store what HTTP and zenoh
deliver) and owns buildings through leases (:mod:`service.workers.owned`,
:mod:`service.store.leases`). Start as many as the buildings need; when one
dies, the others take its buildings over once its leases expire
(``worker_lease_s``).

:class:`WorkerService` composes, in this order: the schema check (the worker
waits for ``quaketag api`` or ``quaketag serve`` to migrate; it never
migrates, so replicas starting together do not race on DDL), the chain's
process pool, the :class:`~service.workers.owned.OwnedWorkers` and the
:class:`~service.workers.owned.StorePoller`. :meth:`WorkerService.stop`
stops polling, finishes what is queued and running, then releases its leases
so another worker takes over at once.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import socket
import time
from concurrent.futures import Executor, ProcessPoolExecutor

from service import migrations
from service.serve import _Lifecycle, run_until_signalled
from service.settings import Settings
from service.store.db import make_engine, make_sessionmaker
from service.workers.assessment import pool_init, warm_up
from service.workers.building import WorkerConfig
from service.workers.owned import OwnedWorkers, StorePoller

log = logging.getLogger(__name__)

SCHEMA_WAIT_S = 120.0
"""How long a starting worker waits for the database to reach the migrations' head."""


def default_worker_name() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


class WorkerService(_Lifecycle):
    """One ``quaketag worker`` process (module docstring); a context manager."""

    def __init__(
        self,
        settings: Settings,
        *,
        chain_processes: int = 1,
        worker_config: WorkerConfig | None = None,
        schema_wait_s: float = SCHEMA_WAIT_S,
    ) -> None:
        self.settings = settings
        self.name = settings.worker_name or default_worker_name()
        self.chain_processes = chain_processes
        self.worker_config = worker_config or WorkerConfig.from_settings(settings)
        self.schema_wait_s = schema_wait_s
        self.engine = None
        self.workers: OwnedWorkers | None = None
        self.poller: StorePoller | None = None
        self._pool: Executor | None = None

    def start(self) -> WorkerService:
        try:
            self.engine = make_engine(self.settings.database_url)
            self._wait_for_schema()
            sessions = make_sessionmaker(self.engine)
            if self.chain_processes > 0:
                self._pool = ProcessPoolExecutor(
                    max_workers=self.chain_processes,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=pool_init,
                )
                self._pool.submit(warm_up)
            self.workers = OwnedWorkers(
                sessions,
                self.worker_config,
                owner=self.name,
                lease_s=self.settings.worker_lease_s,
                chain_executor=self._pool,
            )
            self.workers.start()
            self.poller = StorePoller(
                sessions,
                self.workers,
                poll_s=self.settings.worker_poll_s,
                lookback_s=self.settings.worker_lookback_s,
                history_s=self.worker_config.buffer_s,
                heartbeat_file=self.settings.worker_heartbeat_file,
            )
            self.poller.start()
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_for_schema(self) -> None:
        head = migrations.head_revision()
        deadline = time.monotonic() + self.schema_wait_s
        current = None
        while True:
            try:
                with self.engine.connect() as conn:
                    current = migrations.current_revision(conn)
            except Exception as exc:  # the database may still be starting
                current = f"unreachable ({type(exc).__name__})"
            if current == head:
                return
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"the database is at schema revision {current!r}, not {head!r}, after "
                    f"{self.schema_wait_s:g} s; run `quaketag api` (it migrates) first"
                )
            time.sleep(0.5)

    def stop(self) -> None:
        if self.poller is not None:
            self.poller.stop()
        if self.workers is not None:
            self.workers.stop()
        if self.poller is not None:
            try:
                self.poller.release_all()
            except Exception:
                log.exception("worker %s: could not release its leases", self.name)
            self.poller = None
        self._release_pool_and_engine()


def run(service: WorkerService, *, announce=print) -> int:
    """Start the worker, work until SIGINT or SIGTERM, stop cleanly; exit status 0."""

    def describe() -> str:
        s = service.settings
        return f"polling the store every {s.worker_poll_s:g} s, leases of {s.worker_lease_s:g} s"

    return run_until_signalled(
        service, describe, announce=announce, prog=f"quaketag worker {service.name}"
    )
