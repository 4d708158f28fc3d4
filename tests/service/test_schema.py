"""Schemathesis against the running service's own OpenAPI schema: generated requests for every
operation (admin ones with the token) get no 5xx, and every response (status, content type, headers,
body) conforms to the schema."""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from schemathesis.specs.openapi.checks import positive_data_acceptance  # noqa: E402

from service.launch import ServiceProcess  # noqa: E402

TOKEN = "schema-token"


@pytest.fixture(scope="module")
def running(default_bundle, tmp_path_factory):
    with ServiceProcess(default_bundle, tmp_path_factory.mktemp("schema_state"), token=TOKEN) as svc:
        yield svc


def _fuzz(op, url: str, seen: dict[str, set[int]]):
    key = f"{op.method.upper()} {op.path}"

    @given(case=op.as_strategy())
    @settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    def check(case):
        response = case.call(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=120)
        seen.setdefault(key, set()).add(response.status_code)
        assert response.status_code < 500, f"{case.method} {case.formatted_path}: {response.text[:300]}"
        # positive_data_acceptance is left out: a schema-valid body of random bytes is rightly a 422
        case.validate_response(response, excluded_checks=[positive_data_acceptance])

    return check


def test_every_operation_conforms_to_the_schema(running):
    schema = schemathesis.openapi.from_url(running.url + "/openapi.json")
    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) >= 8
    seen: dict[str, set[int]] = {}
    for op in operations:
        _fuzz(op, running.url, seen)()
    assert len(seen) == len(operations)
    assert all(code < 500 for codes in seen.values() for code in codes)
    assert {200} <= seen["GET /v1/calibration"] and any(c >= 400 for c in seen["POST /v1/detect"])
