"""A short soak (``bench/soak.py``) against a real ``pop serve`` process: a fixed rate of
mixed stateless and session traffic for ~24 s. No request may fail, and the server's RSS may
grow by at most ``RSS_GROWTH_MIB`` after the first window (warm-up). Timings are printed,
never asserted (the build machine's cores are shared)."""

from __future__ import annotations

import sys

from tests.helpers.paths import REPO

BENCH = REPO / "bench"
RATE_HZ, DURATION_S, WINDOW_S = 10.0, 24.0, 6.0
RSS_GROWTH_MIB = 64.0  # after warm-up; the measured growth is printed by the test


def test_a_short_soak_has_no_errors_and_bounded_memory() -> None:
    sys.path.insert(0, str(BENCH))
    from servers import ServerProcess
    from soak import run_soak

    with ServerProcess(pop_torch_threads=1) as server:
        assert server.proc is not None
        report = run_soak(server.url, server.proc.pid, RATE_HZ, DURATION_S, WINDOW_S)
    print("\n" + report.table())
    print(f"RSS growth after the first window: {report.rss_growth_mib():+.1f} MiB")
    assert report.requests == int(RATE_HZ * DURATION_S)
    assert report.errors == 0, report.error_samples
    assert len(report.windows) >= DURATION_S / WINDOW_S
    assert report.rss_growth_mib() < RSS_GROWTH_MIB
