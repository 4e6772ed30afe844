"""A short rolling restart (``bench/rolling_restart.py``): two real ``pop serve`` processes on a
real ``redis-server`` behind the benchmark's readiness-following load balancer, SDK clients
over HTTP and gRPC, one replica restarted while the other serves, then the other. No request
may fail, and each restart must have drained: calls in flight finished, the new ones refused
and retried elsewhere (the replica's drain line). Timings are printed, never asserted."""

from __future__ import annotations

import sys

from tests.helpers.paths import REPO

BENCH = REPO / "bench"


def test_a_rolling_restart_of_two_replicas_fails_no_request(tmp_path) -> None:
    sys.path.insert(0, str(BENCH))
    from rolling_restart import Load, rows, run, table

    phases, samples = run(Load(clients=8, steady_s=2.0), tmp_path)
    print("\n" + table(rows(phases, samples)))
    assert [s.error for s in samples if s.error is not None] == []
    restarts = [p for p in phases if p.events]
    assert len(restarts) == 2
    for restart in restarts:
        drain = restart.drain
        assert drain, f"{restart.name}: no drain line in the replica's log"
        assert drain["finished"] == drain["in_flight"]  # nothing was cut off by the grace
    # the clients of each transport moved to the other replica at a restart. Not at each: a
    # balancer that saw replica 0 unready at the start (a loaded machine, its probe timed
    # out) put every client on replica 1, and only the second restart moves them
    for transport in ("http", "grpc"):
        moved = [sum(p.connections[transport]) for p in restarts]
        assert sum(moved) > 0, (transport, moved)
    assert {s.transport for s in samples} == {"http", "grpc"}
