"""The quaketag service: ingest, per-building workers, store, REST API."""
