"""The closed-loop experiment of docs/results.md in one command (issue 17): the service started
on free loopback ports with the shipped checkpoints, every reported scenario family, `cv`,
`hivt` and `pop` at K = 1 and 3 on the same scenarios, then the report (tables, paired
statistics, one plot per metric) written to OUT/report.md and into docs/results.md, the
plots and each run's summary into docs/closed_loop/.

    python bench/closed_loop.py --scenarios 600 --workers 2 --out runs/closed-loop
    python bench/closed_loop.py --scenarios 200 --family staged --top-k 1 --out runs/cl30
    python bench/closed_loop.py --out runs/closed-loop --report-only   # tables from the runs

Interrupted? The same command with ``--resume`` keeps the finished episodes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from servers import REPO, ServerProcess  # noqa: E402

from pop.sim.cli import PLANNERS, families_of  # noqa: E402
from pop.sim.protocol import ConstantVelocityPredictor, PredictorFactory  # noqa: E402
from pop.sim.remote import ServicePredictor  # noqa: E402
from pop.sim.report import render_report, update_docs  # noqa: E402
from pop.sim.runner import collect_summaries, run_experiment, write_results  # noqa: E402

RUNS: tuple[tuple[str, int], ...] = (("cv", 1), ("hivt", 1), ("pop", 1), ("hivt", 3), ("pop", 3))
DURATION_S = 8.0  # the paper's scored length, after the 5 s lead-in; the conflicts lie in reach


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=600, help="per model and K")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--duration", type=float, default=DURATION_S)
    parser.add_argument(
        "--family", default="all", help="one family, all reported ones, junctions or staged"
    )
    parser.add_argument("--out", type=Path, default=Path("runs/closed-loop"))
    parser.add_argument("--data-dir", type=Path, default=None)
    parser.add_argument("--docs", type=Path, default=REPO / "docs" / "results.md")
    parser.add_argument("--top-k", type=int, nargs="+", default=[1, 3], metavar="K")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)

    if not args.report_only:
        started = time.perf_counter()
        with ServerProcess(pop_torch_threads=1) as server:
            for model, k in [(m, k) for m, k in RUNS if k in args.top_k]:
                factory: PredictorFactory = (
                    ConstantVelocityPredictor
                    if model == "cv"
                    else _Remote(model, server.grpc_target)
                )
                result = run_experiment(
                    factory, args.scenarios, args.seed, k, workers=args.workers,
                    data_dir=args.data_dir, duration_s=args.duration,
                    planner=PLANNERS["predictions-only"], families=families_of(args.family),
                    journal=args.out / f"{model}_k{k}.journal.jsonl", resume=args.resume,
                )  # fmt: skip
                write_results(result, args.out / f"{model}_k{k}")
                print(f"{model} K={k}: {len(result.episodes)} episodes in {result.wall_s:.0f} s",
                      file=sys.stderr)  # fmt: skip
        print(f"all runs: {time.perf_counter() - started:.0f} s", file=sys.stderr)
    # the command that makes these runs (a report-only call names the runs' options)
    command = (
        f"python bench/closed_loop.py --scenarios {args.scenarios} --seed {args.seed} "
        f"--duration {args.duration:g} --family {args.family} "
        f"--top-k {' '.join(map(str, args.top_k))} --workers {args.workers} --out {args.out}"
    )
    (args.out / "report.md").write_text(render_report(args.out, command, args.out, args.out))
    figures = args.docs.parent / "closed_loop"
    update_docs(args.docs, render_report(args.out, command, figures, args.docs.parent))
    summaries = collect_summaries(args.out)
    (figures / "summary.json").write_text(json.dumps(summaries, indent=2) + "\n")
    print(f"report: {args.out / 'report.md'}; {args.docs} and {figures}/ updated", file=sys.stderr)
    return 0


class _Remote:
    """A picklable factory of service predictors (the episode workers are spawned)."""

    def __init__(self, model: str, target: str) -> None:
        self.model, self.target = model, target

    def __call__(self) -> ServicePredictor:
        return ServicePredictor(self.model, self.target)


if __name__ == "__main__":
    sys.exit(main())
