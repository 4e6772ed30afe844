"""``pop-client sim`` (every model: ``hivt`` and ``pop`` through the live service over gRPC,
``cv`` locally) and ``python -m pop.sim`` (the ``cv`` model only, which needs no server).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

from pop.client.grpc import DEFAULT_TARGET
from pop.data.sumo.networks import CITY_NETWORKS, WALKABLE
from pop.sim.families import (
    DEFAULT_FAMILY,
    FAMILIES,
    JUNCTION_FAMILIES,
    REPORTED_FAMILIES,
    STAGED_FAMILIES,
)
from pop.sim.planner import DEFAULT_PLANNER, PREDICTIONS_ONLY
from pop.sim.protocol import ConstantVelocityPredictor, PredictorFactory
from pop.sim.report import families_in, load_runs, paired_table, plot_metrics
from pop.sim.runner import (
    collect_summaries,
    markdown_table,
    run_experiment,
    write_results,
)
from pop.sim.scenario import EPISODE_S

MODELS = ("hivt", "pop", "cv")
PLANNERS = {"predictions-only": PREDICTIONS_ONLY, "sumo-assisted": DEFAULT_PLANNER}


def add_sim_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument(
        "--model",
        choices=MODELS,
        default="cv",
        help="predictor for the neighbours (cv needs no server)",
    )
    parser.add_argument("--scenarios", type=int, default=50, help="scenarios 0..N-1")
    parser.add_argument("--seed", type=int, default=0, help="draws the scenario list")
    parser.add_argument(
        "--top-k",
        type=int,
        nargs="+",
        default=[1],
        metavar="K",
        help="modes the planner avoids (one run per K)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("runs/sim"),
        help="results: OUT/<model>_k<K>/ and OUT/table.md over all runs there",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="episode processes (libsumo runs one simulation per process)",
    )
    parser.add_argument(
        "--duration", type=float, default=EPISODE_S, help="simulated seconds per episode"
    )
    parser.add_argument(
        "--family",
        choices=[*FAMILIES, "all", "junctions", "staged"],
        default=DEFAULT_FAMILY,
        help="scenario family (pop/sim/README.md); all: the reported families in turn; "
        "junctions, staged: issue 17's five, the staged appearances",
    )
    parser.add_argument(
        "--networks",
        nargs="+",
        default=None,
        choices=sorted(CITY_NETWORKS) + sorted(f"{c}{WALKABLE}" for c in CITY_NETWORKS),
        help="cities, used in turn (default: the family's)",
    )
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="cache of networks and demand (default: $POP_DATA_DIR or ./data)",
    )
    parser.add_argument(
        "--trace",
        action="store_true",
        help="keep a per-step log of every episode in episodes.jsonl",
    )
    parser.add_argument(
        "--planner",
        choices=("predictions-only", "sumo-assisted"),
        default="predictions-only",
        help="predictions-only: the ego avoids others only through their predictions (no "
        "ground-truth leader, no SUMO right of way); sumo-assisted: both on as a safety net",
    )
    parser.add_argument(
        "--no-occlusion",
        action="store_true",
        help="sense every vehicle within 50 m, hidden or not (the loop before issue 17)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the episodes of an interrupted run with the same options "
        "(OUT/<model>_k<K>.journal.jsonl) and run only the rest",
    )
    parser.add_argument("--no-progress", action="store_true")
    return parser  # fmt: skip


def families_of(name: str) -> tuple[str, ...]:
    """``all``: the reported families; ``junctions``: issue 17's five; ``staged``: the staged
    appearances (issue 30)."""
    groups = {"all": REPORTED_FAMILIES, "junctions": JUNCTION_FAMILIES, "staged": STAGED_FAMILIES}
    return groups.get(name, (name,))


def run_sim(args: argparse.Namespace, predictor_factory: PredictorFactory) -> int:
    """One experiment per ``--top-k`` value, each written to ``OUT/<model>_k<K>/``; then
    ``OUT/table.md`` and ``OUT/summary.json`` over every run found under ``OUT`` (runs of
    other models into the same folder add their rows)."""
    for k in args.top_k:
        result = run_experiment(
            predictor_factory, args.scenarios, args.seed, k,
            progress=not args.no_progress, workers=args.workers, data_dir=args.data_dir,
            networks=tuple(args.networks) if args.networks else None,
            duration_s=args.duration, trace=args.trace, planner=PLANNERS[args.planner],
            occlusion=not args.no_occlusion, families=families_of(args.family),
            journal=args.out / f"{args.model}_k{k}.journal.jsonl", resume=args.resume,
        )  # fmt: skip
        folder = write_results(result, args.out / f"{result.model}_k{k}")
        print(f"{result.model} K={k}: {len(result.episodes)} episodes in {result.wall_s:.0f} s "
              f"-> {folder}", file=sys.stderr)  # fmt: skip
    summaries = collect_summaries(args.out)
    table = markdown_table(summaries)
    runs = load_runs(args.out)
    families = families_in(runs)
    paired = paired_table(runs, families)
    if paired:
        table += (
            "\npop − hivt, paired by scenario (mean [bootstrap 95 % interval]; McNemar's exact"
            " test on the per-scenario outcome CT > 0):\n\n" + paired
        )
    (args.out / "table.md").write_text(table)
    (args.out / "summary.json").write_text(json.dumps(summaries, indent=2) + "\n")
    plot_metrics(runs, families, args.out)
    print(table)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = add_sim_arguments(argparse.ArgumentParser(
        prog="python -m pop.sim",
        description="SUMO closed loop: an ego plans against predicted neighbours",
    ))  # fmt: skip
    args = parser.parse_args(argv)
    if args.model != "cv":
        parser.error(f"--model {args.model} needs the prediction service: use pop-client sim")
    return run_sim(args, ConstantVelocityPredictor)


def add_sim_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sim",
        help="SUMO closed loop: an ego plans against the service's predictions of its neighbours",
        description="Each 0.1 s the vehicles within 50 m of the ego and in its line of sight "
        "are streamed to the service with the ego as context (one StreamPredict stream per "
        "episode); the ego takes the fastest speed profile whose "
        "6 s rollout stays clear of the neighbours' top-K predicted trajectories.",
    )
    add_sim_arguments(parser)
    parser.add_argument(
        "--target", default=DEFAULT_TARGET, help="gRPC host:port of the service (hivt, pop)"
    )
    parser.set_defaults(handler=sim_main)


def sim_main(args: argparse.Namespace) -> int:
    if args.model == "cv":
        return run_sim(args, ConstantVelocityPredictor)
    from pop.sim.remote import ServicePredictor

    return run_sim(args, functools.partial(ServicePredictor, args.model, args.target))
