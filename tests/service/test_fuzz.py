"""Schemathesis against the service's own OpenAPI document (``/openapi.json`` of a live
server on loopback, API keys on): generated requests, valid and invalid by the schema, for
every operation. No answer may be a 5xx, and every answer must match the document (status
code declared, content type, body schema). Bounded (``MAX_EXAMPLES`` per operation, a few
hundred cases in all) so that it runs in CI in well under a minute."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from tests.helpers.processes import LiveServer, serve

MAX_EXAMPLES = 20
KEY = "fuzz-key"
HEADERS = {"Authorization": f"Bearer {KEY}"}
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]


@pytest.fixture(scope="module")
def fuzzed(registry) -> Iterator[LiveServer]:
    # small limits: generated bodies that pass the schema stay cheap to answer
    with serve(
        registry,
        api_keys=f"{KEY}=fuzz",
        max_agents=16,
        max_points=50,
        max_lanes=50,
        max_lane_points=50,
        max_maps=4,
        max_body_bytes=256 << 10,
        max_map_bytes=256 << 10,
    ) as server:
        yield server


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_no_5xx_and_every_answer_matches_the_schema(fuzzed: LiveServer, mode) -> None:
    document = fuzzed.http.get("/openapi.json").json()
    schema = schemathesis.openapi.from_dict(_without_prefix_items(document))
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10, [op.label for op in operations]
    failures: dict[str, str] = {}
    for operation in operations:

        @given(case=operation.as_strategy(generation_mode=mode))
        @settings(
            max_examples=MAX_EXAMPLES,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,  # the same cases every run: a failure reproduces
            database=None,
            phases=[Phase.generate],  # no shrinking: a failure is reported as found
        )
        def fuzz(case) -> None:
            case.call_and_validate(base_url=fuzzed.url, headers=HEADERS, checks=CHECKS, timeout=30)

        try:
            fuzz()
        except Unsatisfiable:  # nothing to make invalid (no body, no constrained parameter)
            assert mode == GenerationMode.NEGATIVE, operation.label
        except (Exception, BaseExceptionGroup) as e:  # fuzz them all, then report every failure
            failures[operation.label] = f"{type(e).__name__}: {e}"[:2000]
    assert not failures, "\n\n".join(f"{k}: {v}" for k, v in failures.items())


def _without_prefix_items(node):
    """The document with each fixed-length tuple (``prefixItems`` of one type) as an array of
    that type with min/max items: the same constraint, in the form schemathesis 4.32 can
    validate responses against (its 3.1 response check rejects ``prefixItems``; upstream
    issues #3842, #4099). The served document itself stays as FastAPI writes it."""
    if isinstance(node, list):
        return [_without_prefix_items(v) for v in node]
    if not isinstance(node, dict):
        return node
    out = {k: _without_prefix_items(v) for k, v in node.items()}
    items = out.pop("prefixItems", None)
    if items is not None:
        assert all(i == items[0] for i in items), items  # one type: the rewrite is exact
        out.update(items=items[0], minItems=len(items), maxItems=len(items))
    return out


def test_without_a_key_every_operation_but_the_open_ones_is_a_401(fuzzed: LiveServer) -> None:
    from pop.service.http.middleware import is_open_path

    document = fuzzed.http.get("/openapi.json").json()
    schema = schemathesis.openapi.from_dict(_without_prefix_items(document))
    seen: dict[str, set[int]] = {}
    for operation in (result.ok() for result in schema.get_all_operations()):
        _statuses(operation, fuzzed.url, seen.setdefault(operation.label, set()))()
    assert len(seen) >= 10
    for label, statuses in seen.items():
        path = label.split(" ", 1)[1]
        if is_open_path(path):
            assert max(statuses) < 500, (label, statuses)
        else:
            assert statuses == {401}, (label, statuses)


def _statuses(operation, url: str, statuses: set[int]):
    """A few generated calls of ``operation`` without a key, their statuses into ``statuses``."""

    @given(case=operation.as_strategy())
    @settings(
        max_examples=5,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
        phases=[Phase.generate],
    )
    def probe(case) -> None:
        statuses.add(case.call(base_url=url, timeout=30).status_code)

    return probe
