"""The store: SQLAlchemy models (:mod:`.models`), engine and sessions (:mod:`.db`), and the
operations the API, transports and workers use (:mod:`.repository`)."""
