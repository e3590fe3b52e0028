"""The REST API fuzzed from its own OpenAPI schema (schemathesis): requests generated from every operation's
parameters and bodies, valid and not, sent by the surgeon holding the lease to a real server on the simulated
instrument. No request gets a 500, and every response's status, content type and body are as the schema documents.
(A query parameter the schema does not name is ignored, as HTTP servers do: such requests are answered 200.)
Bounded: a fixed number of examples per operation, derandomized, so a run is reproducible and takes about a
minute."""

from __future__ import annotations

import collections
from typing import Any

import httpx
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from server_harness import ServerHandle, alice, bring_to_ready, server_calibration_dir, token_server

__all__ = ["alice", "server_calibration_dir", "token_server"]

EXAMPLES_PER_OPERATION = 8
"""In each mode: requests the schema allows (positive) and requests it forbids (negative)."""
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


def _fuzz(
    operation: Any, mode: GenerationMode, server: ServerHandle, client: httpx.Client, statuses: collections.Counter
) -> None:
    headers = server.headers("alice")

    @settings(
        max_examples=EXAMPLES_PER_OPERATION,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=operation.as_strategy(mode))
    def run(case: schemathesis.Case) -> None:
        # Whatever the previous request did (released the lease, e-stopped, faulted): the surgeon holds the lease.
        client.post("/api/lease/take")
        response = case.call(base_url=server.url, headers=headers, timeout=30)
        statuses[(mode.value, response.status_code)] += 1
        case.validate_response(response, checks=CHECKS)

    try:
        run()
    except Unsatisfiable:
        # No request breaks the schema of an operation that takes no input (GET /api/session): nothing to send.
        assert mode is GenerationMode.NEGATIVE, operation.label


def test_no_fuzzed_request_gets_a_500_and_every_response_is_as_documented(
    token_server: ServerHandle, alice: httpx.Client
) -> None:
    schema = schemathesis.openapi.from_url(f"{token_server.url}/openapi.json")
    statuses: collections.Counter = collections.Counter()
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 20
    for mode in GenerationMode:
        for operation in operations:
            _fuzz(operation, mode, token_server, alice, statuses)
    print("responses by mode and status:", dict(sorted(statuses.items())))
    assert not any(status >= 500 for _, status in statuses)
    # Both kinds reached the server's logic: allowed requests were accepted, forbidden ones refused with a 422.
    assert statuses[("positive", 200)] > len(operations) and statuses[("negative", 422)] > len(operations)
    bring_to_ready(alice)
