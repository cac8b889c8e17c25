"""What a phone and the quaketag service share, without the service's dependencies.

- :mod:`protocol.wire`: the frames a phone sends (binary and JSON);
- :mod:`protocol.keys`: where it sends them (zenoh key expressions, HTTP ingest
  paths, the token as attachment, the ``status`` answer's seq ranges);
- :mod:`protocol.errors`: the refusals both sides name by ``code``;
- :mod:`protocol.senders`: the client side of a transport (:func:`~protocol.senders.open_sender`
  picks ``http``, ``zenoh`` or ``memory``).

Importing it pulls numpy, pydantic and :mod:`pipeline.contract`, never FastAPI,
SQLAlchemy or the store; httpx and zenoh only when their sender is opened.
"""
