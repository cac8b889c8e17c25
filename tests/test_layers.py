"""The phone's side and the pipeline's commands load none of the server.

Each check runs in a fresh interpreter (this one has the service loaded by other
tests) and lists the server's packages found in ``sys.modules`` afterwards.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

SERVER_PACKAGES = ("fastapi", "starlette", "sqlalchemy", "alembic", "uvicorn", "service")


def server_modules_after(code: str) -> list[str]:
    """The server's modules loaded once ``code`` has run in a new interpreter."""
    listed = f"sorted(m for m in sys.modules if m.split('.')[0] in {SERVER_PACKAGES!r})"
    probe = f"{code}\nimport json, sys\nprint(json.dumps({listed}))"
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=120
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "code",
    [
        "import protocol, protocol.keys, protocol.senders, protocol.wire, protocol.errors",
        "import clients.replay",
    ],
)
def test_the_phone_side_imports_no_server(code):
    assert server_modules_after(code) == []


def test_the_pipeline_commands_import_no_server(tmp_path):
    code = f"""
from cli.main import main
for argv in (["assess", "--help"], ["simulate", "--help"]):
    try:
        main(argv)
    except SystemExit:
        pass
assert main(["validate", {str(tmp_path)!r}]) == 1  # an empty folder is no contract folder
"""
    assert server_modules_after(code) == []


def test_the_probe_sees_the_server_when_it_is_loaded():
    assert "sqlalchemy" in server_modules_after("import service.store.chunks")
