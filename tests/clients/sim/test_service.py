"""``pop-client sim`` against the live service: a short closed loop where the ego plans
against ``pop``'s predictions, streamed over gRPC, reports the paper's five metrics."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.helpers.paths import REPO
from tests.helpers.processes import serve


def test_a_short_closed_loop_through_the_service_reports_all_five_metrics(
    registry, tmp_path
) -> None:
    out = tmp_path / "sim"
    with serve(registry) as server:
        run = subprocess.run(
            [sys.executable, "-m", "clients.cli", "sim", "--model", "pop", "--scenarios", "1",
             "--seed", "0", "--top-k", "1", "3", "--duration", "6", "--out", str(out),
             "--target", server.grpc_target, "--no-progress", "--data-dir", str(tmp_path / "d")],
            cwd=REPO, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        streams = server.metric("pop_grpc_requests_total", method="StreamPredict", code="OK")
        ready = server.http.get("/readyz").status_code
    assert run.returncode == 0, run.stderr[-3000:]
    for k in (1, 3):
        summary = json.loads((out / f"pop_k{k}" / "summary.json").read_text())
        assert summary["model"] == "pop" and summary["top_k"] == k
        assert summary["episodes"] == 1
        for metric in ("dist_m", "jerk", "rc", "ct", "rct"):
            assert summary[metric] is not None and summary[metric] >= 0, metric
        assert summary["dist_m"] > 0
    # one stream per episode, each closed cleanly; the table has both rows
    assert streams == 2 and ready == 200
    table = (out / "table.md").read_text()
    assert "| pop | 1 |" in table and "| pop | 3 |" in table


def test_the_paired_table_compares_the_same_scenarios(tmp_path) -> None:
    from clients.sim.runner import paired_table

    def run(model: str, episodes: list[tuple[str, float, int]]) -> None:
        folder = tmp_path / f"{model}_k1"
        folder.mkdir()
        (folder / "summary.json").write_text(json.dumps({"model": model, "top_k": 1}))
        lines = [
            json.dumps({"scenario": {"id": sid}, "dist_m": d, "jerk": 1.0, "rc": 0.5, "ct": ct,
                        "rct": 0})
            for sid, d, ct in episodes
        ]  # fmt: skip
        (folder / "episodes.jsonl").write_text("\n".join(lines) + "\n")

    run("pop", [("a", 110.0, 0), ("b", 50.0, 1), ("c", 20.0, 0)])
    run("hivt", [("a", 100.0, 1), ("b", 40.0, 1), ("d", 5.0, 0)])  # d: pop never ran it
    [row] = paired_table(tmp_path).splitlines()[2:]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:5] == ["1", "2", "+10.00 [+10.00, +10.00]", "+0.00 [+0.00, +0.00]",
                         "+0.00 [+0.00, +0.00]"]  # fmt: skip
    assert cells[5] == "-0.50 [-1.00, +0.00]"  # CT: -1 on a, 0 on b
    # a: only hivt collided; b: both did; one discordant scenario: McNemar p = 1
    assert cells[6:] == ["0", "1", "1", "1.000"]
