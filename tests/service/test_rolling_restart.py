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
    # both replicas served, and the clients moved to the other one at each restart
    assert all(sum(p.connections[t]) for p in restarts for t in ("http", "grpc"))
    assert {s.transport for s in samples} == {"http", "grpc"}
