"""What every ``quaketag`` command shares: the input error, JSON reading, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path


class CliError(Exception):
    """A problem with the user's input, reported without a traceback."""


def read_json(path: str, what: str) -> dict:
    """The JSON object in ``path``; :class:`CliError` naming ``what`` when it is not one."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
        if not isinstance(doc, dict):
            raise CliError(f"{what} {path} must hold a JSON object")
        return doc
    except OSError as exc:
        raise CliError(f"cannot read {what} {path}: {exc.strerror}") from exc
    except json.JSONDecodeError as exc:
        raise CliError(f"{what} {path} is not valid JSON: {exc}") from exc


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write via a temporary file and rename, so a failure never leaves half a file
    (``str``: UTF-8 text)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise CliError(f"cannot write {path}: {exc.strerror}") from exc
