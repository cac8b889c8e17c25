"""Read APIs never leak device credentials (RELIABILITY_TESTS E8, OWASP API3:2023).

Devices of two buildings are registered, each building gets an assessment whose
provenance names its phones, and then every GET operation of the app's OpenAPI schema is
called with every real id for its path parameters (and once more with each boolean query
flag on, e.g. ``provenance``), as the admin. No response body may contain any device's
token or the SHA-256 hex the store keeps of it, and no JSON or XML response may carry a
field named like a credential.
"""

from __future__ import annotations

import itertools
import json
import re

from service.store.assessments import save_assessment
from service.store.devices import hash_token
from service.store.transactions import unit_of_work
from tests.service.helpers import BUILDING, admin, bearer, device_doc, make_frame
from tests.service.test_api_ingest import post_frames

OTHER = {**BUILDING, "building_id": "b18", "name": "Annex", "story_heights_m": [3.5, 3.5]}

CREDENTIAL_NAME = re.compile(
    r"(^|[_.:-])(token|hash|secret|password|passwd|api_?key|key)s?($|[_.:-])", re.I
)
"""A field named like a credential: ``token``, ``token_hash``, ``admin_key``, ``secret`` ..."""
NOT_CREDENTIALS = {"token_issued_at"}
"""Named like one but not one: the time a device's token was issued (``GET /v1/devices/{id}``)."""


def assessment(building: dict, device_ids: list[str]) -> dict:
    n = len(building["story_heights_m"])
    return {
        "building_id": building["building_id"],
        "event": {"start": "2026-01-01T00:00:05.000Z", "end": "2026-01-01T00:00:20.000Z"},
        "tag": "green",
        "max_peak_idr": 0.002,
        "stories": [{"story": k, "peak_idr": 0.002, "source": "measured"} for k in range(1, n + 1)],
        "floors": [
            {
                "floor": f,
                "devices_used": [d for d in device_ids if f"-f{f}-" in d],
                "devices_rejected": [],
                "peak_displacement_m": 0.001 * f,
            }
            for f in range(n + 1)
        ],
        "provenance": {"phones": [{"device_id": d, "used": True} for d in device_ids]},
    }


def keys_of(value) -> set[str]:
    """Every object key in a JSON document, at any depth."""
    if isinstance(value, dict):
        return set(value) | set().union(*(keys_of(v) for v in value.values()))
    if isinstance(value, list):
        return set().union(*(keys_of(v) for v in value))
    return set()


def xml_names(text: str) -> set[str]:
    """Element and attribute names of an XML document (QuakeML, StationXML)."""
    names = set(re.findall(r"<\s*/?\s*([A-Za-z_][\w:.-]*)", text))
    return names | set(re.findall(r"\s([A-Za-z_][\w:.-]*)\s*=\s*\"", text))


def test_no_get_route_exposes_a_token_or_its_hash(app, client, sessions):
    ids = {
        "b17": ["b17-f0-p01", "b17-f1-p01", "b17-f4-p02"],
        "b18": ["b18-f0-p01", "b18-f2-p01"],
    }
    tokens: dict[str, str] = {}
    for building in (BUILDING, OTHER):
        assert client.post("/v1/buildings", json=building, headers=admin()).status_code == 201
        for device_id in ids[building["building_id"]]:
            floor = int(device_id.split("-f")[1].split("-")[0])
            doc = {**device_doc(device_id, floor), "building_id": building["building_id"]}
            r = client.post("/v1/devices", json=doc, headers=admin())
            assert r.status_code == 201, r.text
            tokens[device_id] = r.json()["token"]
    # data through the tokens, so the stores behind the exports hold something of each
    for device_id, token in tokens.items():
        assert post_frames(client, token, [make_frame(device_id, 0)]).status_code == 200
    with sessions() as session, unit_of_work(session):
        for building in (BUILDING, OTHER):
            bid = building["building_id"]
            save_assessment(session, bid, assessment(building, ids[bid]))
    secrets = {t.lower() for t in tokens.values()}
    secrets |= {hash_token(t) for t in tokens.values()}
    assert len(secrets) == 2 * len(tokens)

    fill = {"building_id": ["b17", "b18"], "device_id": sorted(tokens)}
    called = []
    for path, operations in app.openapi()["paths"].items():
        op = operations.get("get")
        if op is None:
            continue
        params = op.get("parameters", [])
        names = [p["name"] for p in params if p["in"] == "path"]
        assert set(names) <= set(fill), f"{path}: no ids to fill {names} with"
        flags = [
            p["name"]
            for p in params
            if p["in"] == "query" and p.get("schema", {}).get("type") == "boolean"
        ]
        queries = [{}] + [{flag: "true"} for flag in flags]
        for values in itertools.product(*(fill[n] for n in names)):
            url = path
            for name, value in zip(names, values, strict=True):
                url = url.replace("{" + name + "}", value)
            for query in queries:
                # admin and a device's bearer: whatever a caller with credentials could read
                headers = {**admin(), **bearer(tokens["b17-f1-p01"])}
                r = client.get(url, params=query, headers=headers)
                assert r.status_code < 500, (url, r.text[:300])
                called.append((url, query, r.status_code))
                body = r.content.decode("utf-8", errors="replace").lower()
                leaked = [s for s in secrets if s in body]
                assert not leaked, f"GET {url} {query} leaks {len(leaked)} credential(s)"
                kind = r.headers.get("content-type", "")
                if "json" in kind:
                    names_seen = keys_of(json.loads(r.content))
                elif "xml" in kind:
                    names_seen = xml_names(r.text)
                else:
                    names_seen = set()
                bad = {k for k in names_seen if CREDENTIAL_NAME.search(k)} - NOT_CREDENTIALS
                assert not bad, f"GET {url} {query} has credential-like fields {sorted(bad)}"
    # the walk reached every read path, and the per-building ones answered for both buildings
    paths_called = {url for url, _, _ in called}
    assert {"/v1/buildings/b17/assessment", "/v1/buildings/b18/assessment"} <= paths_called
    assert all(f"/v1/devices/{d}" in paths_called for d in tokens)
    ok = {(url, tuple(q)) for url, q, status in called if status == 200}
    assert ("/v1/buildings/b18/assessment", ("provenance",)) in ok
    assert ("/v1/devices/b18-f2-p01", ()) in ok


def test_the_credential_name_rule_catches_what_it_should():
    for name in ("token", "token_hash", "device_token", "admin_key", "apiKey", "secret", "x.hash"):
        assert CREDENTIAL_NAME.search(name), name
    for name in ("tokenizer", "hashtag", "max_peak_idr", "devices_used", "keyword"):
        assert not CREDENTIAL_NAME.search(name), name
