"""Per-building workers: STA/LTA per device, coincidence, event life, assessment via the chain.

- the per-device STA/LTA trigger is :mod:`pipeline.trigger` (phones run the same one);
- :mod:`service.workers.coincidence`: the building-level network trigger;
- :mod:`service.workers.buffer`: one device's bounded stream state;
- :mod:`service.workers.building`: one building's event state machine (time bases);
- :mod:`service.workers.assessment`: stored chunks to the chain's input, the chain;
- :mod:`service.workers.jobs`: the assessment jobs' runner (``serve`` and ``worker``);
- :mod:`service.workers.messages`: what the worker thread's queue carries;
- :mod:`service.workers.manager`: the queue, the worker thread, the job runner;
- :mod:`service.workers.owned`: ``quaketag worker``'s leases and store poller;
- :mod:`service.workers.recovery`: the state rebuilt from the store after a restart.
"""

from service.workers.building import AssessmentJob, BuildingWorker, WorkerConfig
from service.workers.manager import Workers

__all__ = ["AssessmentJob", "BuildingWorker", "WorkerConfig", "Workers"]
