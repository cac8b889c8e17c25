"""Per-building workers: STA/LTA per device, coincidence, event life, assessment via the chain.

- :mod:`service.workers.detector`: the per-device STA/LTA trigger;
- :mod:`service.workers.coincidence`: the building-level network trigger;
- :mod:`service.workers.buffer`: one device's bounded stream state;
- :mod:`service.workers.building`: one building's event state machine (time bases);
- :mod:`service.workers.assessment`: stored chunks to the chain's input, the chain;
- :mod:`service.workers.manager`: the queue, the threads and the pool;
- :mod:`service.workers.recovery`: the state rebuilt from the store after a restart.
"""

from service.workers.building import AssessmentJob, BuildingWorker, WorkerConfig
from service.workers.manager import Workers

__all__ = ["AssessmentJob", "BuildingWorker", "WorkerConfig", "Workers"]
