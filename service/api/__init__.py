"""The REST API (FastAPI): :func:`service.api.app.create_app` builds it."""
