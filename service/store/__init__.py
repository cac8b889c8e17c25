"""The store: all of quaketag's SQL, one module per resource.

- :mod:`.models` (the schema), :mod:`.db` (engines, sessions, the storage alarm);
- :mod:`.buildings`, :mod:`.devices`, :mod:`.noise`, :mod:`.chunks`, :mod:`.events`,
  :mod:`.assessments`, :mod:`.leases`, :mod:`.gaps`: what the API, the transports and
  the workers read and write, each function in the caller's transaction;
- :mod:`.transactions`: the units of work, which commit (:func:`.transactions.unit_of_work`,
  ingest's :func:`.transactions.commit_chunks`), and :mod:`.group_commit`, HTTP ingest's;
- :mod:`.sql`: the driver-level statements the resource modules share.

Problems the caller caused raise the :mod:`service.errors` classes (``NotFound``,
``Conflict``, ``InvalidInput``).
"""
