"""deploy/: the compose file's structure, its commands and settings, the zenoh router config.

Docker does not run here; ``tests/service/test_scale_out.py`` runs the same
topology as local processes. This file checks what that test cannot: that
every service the topology needs is present with a healthcheck where it
serves, that each ``quaketag`` command parses with the real CLI parser, that
every ``QUAKETAG_*`` variable is a real :class:`service.settings.Settings`
field, and that the router config is router mode with multicast scouting off.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest
import yaml

from cli.main import build_parser
from service.settings import Settings

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
REQUIRED = {"zenoh", "postgres", "api", "worker", "replay"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())


def quaketag_commands(service: dict) -> list[list[str]]:
    """The ``quaketag ...`` command lines of a service (``sh -c "a && b"`` split at ``&&``)."""
    command = service.get("command")
    if command is None:
        return []
    if isinstance(command, str):
        command = shlex.split(command)
    if command[:2] == ["sh", "-c"]:
        return [shlex.split(part) for part in command[2].split("&&")]
    return [command]


def strip_json5(text: str) -> str:
    """JSON5-ish to JSON: drop // comments, quote bare keys, drop trailing commas."""
    text = re.sub(r"^\s*//.*$", "", text, flags=re.MULTILINE)
    text = re.sub(r"([{,]\s*)([A-Za-z_][A-Za-z0-9_]*)\s*:", r'\1"\2":', text)
    return re.sub(r",(\s*[}\]])", r"\1", text)


def test_the_topology_has_every_service(compose):
    services = compose["services"]
    assert set(services) >= REQUIRED
    assert services["zenoh"]["image"].split(":")[0] == "eclipse/zenoh"
    assert services["postgres"]["image"].split(":")[0] == "postgres"
    assert "demo" in services["replay"]["profiles"]
    assert any("pgdata:" in v for v in services["postgres"]["volumes"])


def test_at_least_two_workers(compose):
    worker = compose["services"]["worker"]
    replicas = worker.get("deploy", {}).get("replicas", 1)
    assert replicas >= 2


def test_commands_are_real_quaketag_subcommands(compose):
    parser = build_parser()
    seen = {}
    for name, service in compose["services"].items():
        for argv in quaketag_commands(service):
            if argv[0] != "quaketag":
                continue
            args = parser.parse_args(argv[1:])  # SystemExit (a failure) on a bad argument
            seen.setdefault(name, []).append(args.command)
    assert seen["api"] == ["api"]
    assert seen["worker"] == ["worker"]
    assert seen["replay"] == ["simulate", "replay"]


def test_every_quaketag_variable_is_a_setting(compose):
    fields = {f"QUAKETAG_{name.upper()}" for name in Settings.model_fields}
    used = set()
    for service in compose["services"].values():
        for key in service.get("environment") or {}:
            if key.startswith("QUAKETAG_"):
                used.add(key)
    assert used, "the services are configured through QUAKETAG_* variables"
    assert used <= fields, sorted(used - fields)
    assert "QUAKETAG_DATABASE_URL" in compose["services"]["worker"]["environment"]


def test_the_services_that_serve_have_healthchecks(compose):
    services = compose["services"]
    for name in ("postgres", "api", "worker"):
        check = services[name].get("healthcheck")
        assert check and check.get("test"), name
    depends = services["worker"]["depends_on"]
    assert depends["api"]["condition"] == "service_healthy"
    assert services["api"]["depends_on"]["postgres"]["condition"] == "service_healthy"


def test_the_api_connects_to_the_router(compose):
    env = compose["services"]["api"]["environment"]
    assert env["QUAKETAG_ZENOH_CONNECT"] == "tcp/zenoh:7447"
    mounts = compose["services"]["zenoh"]["volumes"]
    assert any(m.startswith("./zenoh-router.json5:") for m in mounts)


def test_the_router_config_is_router_mode_without_multicast():
    config = json.loads(strip_json5((DEPLOY / "zenoh-router.json5").read_text()))
    assert config["mode"] == "router"
    assert "tcp/0.0.0.0:7447" in config["listen"]["endpoints"]
    assert config["scouting"]["multicast"]["enabled"] is False


def test_the_dockerfile_is_slim_non_root_with_a_healthcheck():
    text = (DEPLOY / "Dockerfile").read_text()
    assert "FROM python:3.11-slim" in text
    assert "torch==2.13.0" in text and "download.pytorch.org/whl/cpu" in text
    assert re.search(r"^USER (?!root)\S+", text, flags=re.MULTILINE)
    assert "HEALTHCHECK" in text and "/healthz" in text
