"""Schema-driven fuzzing of the HTTP API from its own OpenAPI document (schemathesis), bounded.

schemathesis reads ``/openapi.json`` of a live ``modiff serve`` and generates requests for every
operation, valid by the schema and not (its positive and negative modes), within an example budget
per operation. Every response must be a non-5xx whose status, content type, headers and body match
what the document declares. ``FUZZ_EXAMPLES`` sets the budget (the CI default is small).
"""

from __future__ import annotations

import os

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance, not_a_server_error, response_headers_conformance, response_schema_conformance,
    status_code_conformance,
)

from reliability_support import TRIED, assert_healthy

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "25"))
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance,
          response_headers_conformance]


@pytest.fixture(scope="module")
def fuzz_schema(live):
    return schemathesis.openapi.from_url(live.url + "/openapi.json")


schema = schemathesis.pytest.from_fixture("fuzz_schema")


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
def test_every_operation_conforms(case):
    TRIED[f"schemathesis/{case.method} {case.path}"] += 1
    case.call_and_validate(checks=CHECKS, timeout=30)


def test_service_healthy_after_fuzzing(live):
    assert_healthy(live.url)
