"""What each change of issue 15 did, measured on the same scenes: ``pop ablation``.

    pop ablation --before OLD/pop.pt [--sim-only runs/pop-sim.pt]

Rows, each a predictor on the same masked scenes:

1. ``before``: a checkpoint of the earlier design (one decoding pass scored from the mode
   query alone, soft-target classification, vehicles only, the earlier data);
2. ``proposals``: the shipped ``pop``'s first-pass proposals, ranked by the refined scores
   (what the refinement adds to the trajectories);
3. ``refined, T=1``: the refined modes with the logits as trained (what the mixture
   classification gives before calibration);
4. ``pop``: the shipped model, refined and with the temperature fitted on val;
5. ``sim only`` (optional): ``pop`` trained without the real NGSIM windows.

Each on the SUMO val windows (focal agents), the AV2 fixtures and the NGSIM val windows
(every scored agent), at k = 5, 50 and random; written as markdown and JSON.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from torch import nn

from pop.model.baselines import ConstantVelocityPredictor
from pop.model.checkpoint import LoadedModel, load_checkpoint
from pop.model.data.av2 import load_av2_scenario
from pop.model.data.store import SplitReader
from pop.model.evaluate import (
    BASELINE,
    NGSIM_MIN_FUTURE_STEPS,
    RANDOM,
    SCORED,
    EvaluationResults,
    evaluate,
    ngsim_shards,
    split_scenes,
)
from pop.model.network import Output
from pop.model.prediction import Predictor
from pop.model.predictor import NeuralPredictor

ABLATION_LENGTHS = (5, 50, RANDOM)
COLUMNS = ("minFDE1", "minFDE6", "brier-minFDE6", "top1-is-best", "ECE6")


class ProposalView(nn.Module):
    """A refining network that answers with its first-pass proposals, scored as refined."""

    def __init__(self, network: nn.Module):
        super().__init__()
        self.network = network

    def forward(self, batch, reconstruct: bool = False) -> Output:
        out = self.network(batch, reconstruct)
        return replace(out, loc=out.proposal_loc)


def variants(before: Path, shipped: Path, sim_only: Path | None) -> list[NeuralPredictor]:
    """The predictors of the rows (constant velocity is added by ``run_ablation``)."""

    def named(loaded: LoadedModel, name: str) -> NeuralPredictor:
        predictor = NeuralPredictor(loaded, jit=False)
        predictor.name = name
        return predictor

    rows = [named(load_checkpoint(before), "before")]
    proposals = load_checkpoint(shipped)
    if proposals.network.config.decoder != "refine":
        raise ValueError(f"{shipped}: the shipped checkpoint has no refinement stage")
    proposals.network = ProposalView(proposals.network)  # type: ignore[assignment]
    rows.append(named(proposals, "proposals"))
    uncalibrated = load_checkpoint(shipped)
    uncalibrated.network.config = replace(uncalibrated.network.config, temperature=1.0)
    rows.append(named(uncalibrated, "refined, T=1"))
    rows.append(named(load_checkpoint(shipped), "pop"))
    if sim_only is not None:
        rows.append(named(load_checkpoint(sim_only), "sim only"))
    return rows


def run_ablation(
    before: Path,
    shipped: Path,
    data_dir: Path,
    av2_dir: Path,
    sim_only: Path | None = None,
    every: int = 10,
    seed: int = 0,
) -> dict[str, EvaluationResults]:
    predictors: list[Predictor] = [
        ConstantVelocityPredictor(),
        *variants(before, shipped, sim_only),
    ]
    val = SplitReader(data_dir, "val")
    real = set(ngsim_shards(val))
    simulated = [k for k in range(len(val.shard_names)) if k not in real]
    scenes, count = split_scenes(val, every, simulated)
    sections = {
        "sumo": evaluate(
            predictors,
            scenes,
            ABLATION_LENGTHS,
            seed=seed,
            total=count,
            dataset=f"SUMO val windows (focal agents, every {every})",
        )  # fmt: skip
    }
    folders = sorted(p for p in av2_dir.iterdir() if p.is_dir())
    sections["av2"] = evaluate(
        predictors, [load_av2_scenario(p) for p in folders], ABLATION_LENGTHS, seed=seed,
        agents=SCORED, dataset=f"Argoverse 2 fixtures ({len(folders)} scenes, scored agents)",
    )  # fmt: skip
    windows, num_windows = split_scenes(val, 1, sorted(real))
    sections["ngsim"] = evaluate(
        predictors, windows, ABLATION_LENGTHS, seed=seed, total=num_windows, agents=SCORED,
        min_future_steps=NGSIM_MIN_FUTURE_STEPS,
        dataset=f"NGSIM val windows ({num_windows}, scored agents)",
    )  # fmt: skip
    return sections


def ablation_markdown(sections: dict[str, EvaluationResults], command: str) -> str:
    lines = [
        "# What each change of the decoder and the data did (`pop ablation`)",
        "",
        f"command: `{command}`",
        "",
        "Cells: the value, and in brackets the ratio to constant velocity for the "
        "displacement metrics. top1-is-best: share of agents whose most probable mode is "
        "the best (smallest FDE) of the six; ECE6: expected calibration error of the six "
        "mode probabilities against being the best mode (10 bins).",
        "",
    ]
    for results in sections.values():
        lines += [f"## {results.dataset}", ""]
        for length in results.lengths:
            lines += [
                f"### k = {length}",
                "",
                "| row | " + " | ".join(COLUMNS) + " | agents |",
                "|---|" + "---:|" * (len(COLUMNS) + 1),
            ]
            for name in results.predictors:
                cells = []
                for metric in COLUMNS:
                    value = results.metric(name, length, metric)
                    base = results.metric(BASELINE, length, metric)
                    ratio = metric.startswith(("min", "brier")) and name != BASELINE
                    cells.append(f"{value:.2f} ({value / base:.2f}×)" if ratio else f"{value:.2f}")
                count = results.counts[name][length]
                lines.append(f"| {name} | " + " | ".join(cells) + f" | {count} |")
            lines.append("")
    return "\n".join(lines)


def write_ablation(sections: dict[str, EvaluationResults], path: Path, command: str) -> None:
    from pop.model.evaluate import results_to_dict

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(ablation_markdown(sections, command), encoding="utf-8")
    path.with_suffix(".json").write_text(
        json.dumps({k: results_to_dict(v) for k, v in sections.items()}, indent=1)
    )
