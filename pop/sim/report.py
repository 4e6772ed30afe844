"""The closed-loop experiment's report over every run under one folder (``<model>_k<K>/``):
the paper's five metrics per family, the critical events that follow an appearance, the paired
statistics of ``pop`` against ``hivt`` (bootstrap intervals, McNemar's exact test) and one
plot per metric. ``bench/closed_loop.py`` writes it into docs/results.md.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pop.sim.families import DEFAULT_FAMILY, FAMILIES
from pop.sim.metrics import Collision
from pop.sim.stats import mcnemar_exact, mcnemar_power, paired_bootstrap, scenarios_for_power

MODEL_ORDER = {"cv": 0, "hivt": 1, "pop": 2}
COLOURS = {"cv": "#888888", "hivt": "#e07b00", "pop": "#1f6fd1"}
DOCS_BEGIN = "<!-- closed-loop report: begin (bench/closed_loop.py writes this part) -->"
DOCS_END = "<!-- closed-loop report: end -->"

Run = tuple[str, int]  # (model, K)


def load_runs(root: Path) -> dict[Run, list[dict]]:
    """Every run's episodes, ``root/<model>_k<K>/episodes.jsonl``, in the table's order."""
    runs = {}
    for path in root.glob("*_k*/episodes.jsonl"):
        model, _, k = path.parent.name.rpartition("_k")
        lines = path.read_text().splitlines()
        runs[(model, int(k))] = [json.loads(line) for line in lines if line.strip()]
    return dict(sorted(runs.items(), key=lambda r: (MODEL_ORDER.get(r[0][0], 9), r[0])))


def critical_events(episode: dict) -> list[Collision]:
    """The episode's collisions the ego caused (CT) and its near misses."""
    events = [Collision(**c) for c in episode["collisions"]]
    near = [Collision(**c) for c in episode.get("near_misses", [])]
    return [e for e in events if e.kind == "front_side"] + near


def family_of(episode: dict) -> str:
    return episode["scenario"].get("family", DEFAULT_FAMILY)


def families_in(runs: dict[Run, list[dict]]) -> list[str]:
    """The families the runs' episodes are of, in ``FAMILIES`` order."""
    present = {family_of(e) for episodes in runs.values() for e in episodes}
    return [f for f in FAMILIES if f in present]


def metrics_row(episodes: Sequence[dict]) -> dict:
    """The paper's aggregates (means of DIST, JERK, RC; sums of CT, RCT) and the events."""
    events = [e for ep in episodes for e in critical_events(ep)]
    after = sum(e.after_appearance for e in events)
    partial = sum(e.partially_observed for e in events)
    first_second = [x for ep in episodes for x in ep.get("appearance_ade_1s", [])]
    appeared = sum(ep.get("appearances", 0) for ep in episodes)
    near = sum(ep.get("near_appearances", 0) for ep in episodes)
    return {
        "episodes": len(episodes),
        "dist_m": float(np.mean([ep["dist_m"] for ep in episodes])),
        "jerk": float(np.mean([ep["jerk"] for ep in episodes])),
        "rc": float(np.mean([ep["rc"] for ep in episodes])),
        "ct": sum(ep["ct"] for ep in episodes),
        "rct": sum(ep["rct"] for ep in episodes),
        "near_misses": sum(len(ep.get("near_misses", [])) for ep in episodes),
        "events": len(events),
        "after_appearance": after,
        "partially_observed": partial,
        "appearances": appeared,
        "near_appearances": near,
        "first_second_m": float(np.mean(first_second)) if first_second else None,
    }


def _share(part: int, whole: int) -> str:
    return f"{part}/{whole} ({100 * part / whole:.0f} %)" if whole else "0/0"


def metrics_table(runs: dict[Run, list[dict]], families: Sequence[str]) -> str:
    """Per family (and over all), per run: the five metrics, the near misses, the share of
    critical events (CT collisions and near misses) that follow an agent unseen or seen for
    at most a second since it appeared, and of those whose agent had been seen for less
    than 5 s; the appearances within 30 m and the first-second error of the most likely
    mode."""
    lines = [
        "| family | model | K | episodes | DIST ↑ (m) | JERK ↓ (m/s³) | RC ↓ (m/s²) | CT ↓ | "
        "RCT ↓ | near misses | events after an appearance | events, other seen < 5 s | "
        "appeared within 30 m | first-second error (m) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in [*families, "all"]:
        for (model, k), episodes in runs.items():
            chosen = [e for e in episodes if name == "all" or family_of(e) == name]
            if not chosen:
                continue
            m = metrics_row(chosen)
            error = "–" if m["first_second_m"] is None else f"{m['first_second_m']:.2f}"
            label = f"**{name}**" if name == "all" else name
            lines.append(
                f"| {label} | {model} | {k} | {m['episodes']} | {m['dist_m']:.1f} | "
                f"{m['jerk']:.2f} | {m['rc']:.3f} | {m['ct']} | {m['rct']} | {m['near_misses']} "
                f"| {_share(m['after_appearance'], m['events'])} | "
                f"{_share(m['partially_observed'], m['events'])} | "
                f"{_share(m['near_appearances'], m['appearances'])} | {error} |"
            )
    return "\n".join(lines) + "\n"


def paired_row(a: dict[str, dict], b: dict[str, dict], label: str, seed: int = 0) -> str | None:
    """One row of ``a - b`` over the scenarios both ran (episodes by scenario id): the mean
    difference of DIST, JERK, RC and CT with bootstrap 95 % intervals, the CT ratio, and
    McNemar's exact test on the per-scenario outcome "the ego caused a collision" (CT > 0)."""
    common = sorted(set(a) & set(b))
    if not common:
        return None
    cells = []
    for key in ("dist_m", "jerk", "rc", "ct"):
        mean, low, high = paired_bootstrap(
            [b[s][key] for s in common], [a[s][key] for s in common], seed=seed
        )
        cells.append(f"{mean:+.2f} [{low:+.2f}, {high:+.2f}]")
    hit_a = [a[s]["ct"] > 0 for s in common]
    hit_b = [b[s]["ct"] > 0 for s in common]
    test = mcnemar_exact(hit_a, hit_b)
    both = sum(x and y for x, y in zip(hit_a, hit_b, strict=True))
    ct_a, ct_b = sum(a[s]["ct"] for s in common), sum(b[s]["ct"] for s in common)
    ratio = f"{ct_a / ct_b:.2f}" if ct_b else "–"
    return (
        f"| {label} | {len(common)} | {' | '.join(cells)} | {ct_a} / {ct_b} = {ratio} | "
        f"{test.only_a} | {test.only_b} | {both} | {_p(test.p_value)} |"
    )


def _p(p_value: float) -> str:
    return f"{p_value:.3f}" if p_value >= 0.001 else f"{p_value:.1e}"


def both_ran(runs: dict[Run, list[dict]], a: str, b: str) -> list[int]:
    """The K values at which both ``a`` and ``b`` have a run, ascending."""
    return sorted(k for m, k in runs if m == a and (b, k) in runs)


def paired_table(
    runs: dict[Run, list[dict]], families: Sequence[str], a: str = "pop", b: str = "hivt"
) -> str:
    """``a`` against ``b`` scenario by scenario, per K over all families and per family."""
    lines = [
        f"| K / family | scenarios | Δ DIST (m) | Δ JERK (m/s³) | Δ RC (m/s²) | Δ CT | "
        f"CT {a} / {b} | collided: only {a} | only {b} | both | McNemar p |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for k in both_ran(runs, a, b):
        for name in ["all", *families]:
            by_id = [
                {e["scenario"]["id"]: e for e in runs[(m, k)]
                 if name == "all" or family_of(e) == name}
                for m in (a, b)
            ]  # fmt: skip
            row = paired_row(by_id[0], by_id[1], f"K={k} {'**all**' if name == 'all' else name}")
            if row:
                lines.append(row)
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""


CLAIMED_REDUCTION = 0.25  # the paper's claim: 25 % fewer collisions than the teacher
TARGET_POWER = 0.8


def power_table(runs: dict[Run, list[dict]], a: str = "pop", b: str = "hivt") -> str:
    """Per K, what a run of ``a`` against ``b`` could tell: taking the run as the pilot, the
    share of scenarios where ``b`` caused a collision (c) and the share where exactly one of
    them did (d), the power McNemar's exact test had to detect ``a`` colliding
    ``CLAIMED_REDUCTION`` less than ``b`` over the scenarios run, and how many scenarios reach
    ``TARGET_POWER``. Under that alternative the discordant scenarios split as
    b-only (d + r·c)/2 and a-only (d − r·c)/2 (their difference is the r·c fewer collisions);
    a run with fewer discordant scenarios than r·c is taken to have r·c."""
    lines = [
        f"| K | scenarios | {b} collided (c) | discordant (d) | power for {a} ≤ "
        f"{1 - CLAIMED_REDUCTION:.2f}× {b} | scenarios for {TARGET_POWER:.0%} power |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for k in both_ran(runs, a, b):
        by_id = [{e["scenario"]["id"]: e for e in runs[(m, k)]} for m in (a, b)]
        common = sorted(set(by_id[0]) & set(by_id[1]))
        if not common:
            continue
        hit_a = [by_id[0][s]["ct"] > 0 for s in common]
        hit_b = [by_id[1][s]["ct"] > 0 for s in common]
        c = sum(hit_b) / len(common)
        d = sum(x != y for x, y in zip(hit_a, hit_b, strict=True)) / len(common)
        shift = CLAIMED_REDUCTION * c
        d = max(d, shift)
        only_a, only_b = (d - shift) / 2, (d + shift) / 2
        power = mcnemar_power(only_a, only_b, len(common)) if shift else 0.0
        needed = scenarios_for_power(only_a, only_b, TARGET_POWER) if shift else None
        lines.append(
            f"| {k} | {len(common)} | {c:.3f} | {d:.3f} | {power:.2f} | "
            f"{needed if needed is not None else '–'} |"
        )
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""


PLOTTED = (  # (key, label, mean or sum)
    ("dist_m", "DIST ↑ (m)", "mean"),
    ("jerk", "JERK ↓ (m/s³)", "mean"),
    ("rc", "RC ↓ (m/s²)", "mean"),
    ("ct", "CT ↓ (collisions)", "sum"),
    ("rct", "RCT ↓ (rear-end)", "sum"),
)


def plot_metrics(runs: dict[Run, list[dict]], families: Sequence[str], out_dir: Path) -> list[Path]:
    """One PNG per metric: a group of bars per family (and all), one bar per run; means
    carry their standard error over episodes, sums are counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    groups = [*families, "all"]
    width = 0.8 / max(len(runs), 1)
    paths = []
    for key, label, how in PLOTTED:
        fig, ax = plt.subplots(figsize=(1.6 * len(groups) + 2, 3.4))
        for j, ((model, k), episodes) in enumerate(runs.items()):
            values, errors = [], []
            for name in groups:
                x = np.array([e[key] for e in episodes if name == "all" or family_of(e) == name],
                             float)  # fmt: skip
                values.append((x.mean() if how == "mean" else x.sum()) if len(x) else 0.0)
                sem = x.std(ddof=1) / np.sqrt(len(x)) if how == "mean" and len(x) > 1 else 0.0
                errors.append(sem)
            positions = np.arange(len(groups)) + (j - (len(runs) - 1) / 2) * width
            ax.bar(positions, values, width, yerr=errors if how == "mean" else None, capsize=2,
                   color=COLOURS.get(model, "#555555"), alpha=1.0 if k == 1 else 0.55,
                   label=f"{model} K={k}")  # fmt: skip
        ax.set_xticks(np.arange(len(groups)), groups)
        ax.set_title(f"closed loop, per family: {label}", fontsize=10)
        ax.legend(fontsize=7, ncols=len(runs))
        fig.tight_layout()
        path = out_dir / f"closed_loop_{key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def run_details(root: Path, runs: dict[Run, list[dict]]) -> str:
    """Per run: episodes, skipped scenarios, the time its episodes took (summed over the
    parallel workers), the loop's speed, the predictor's latency and the sensor's load."""
    lines = [
        "| model | K | episodes | skipped | episode time (min) | s/episode | steps/s "
        "| predict ms/frame | agents/frame | planner fallback |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for model, k in runs:
        path = root / f"{model}_k{k}" / "summary.json"
        if not path.is_file():
            continue
        s = json.loads(path.read_text())
        # the episodes' own wall times (a resumed run's summary has only its last part's)
        minutes = sum(e["wall_s"] for e in runs[(model, k)]) / 60
        lines.append(
            f"| {model} | {k} | {s['episodes']} | {s.get('skipped', 0)} | {minutes:.1f} "
            f"| {s['episode_wall_s']:.2f} | {s['steps_per_s']:.0f} | {s['mean_predict_ms']:.1f} "
            f"| {s['mean_agents']:.1f} | {100 * s['planner_failure_rate']:.1f} % |"
        )
    return "\n".join(lines) + "\n"


def render_report(root: Path, command: str, figures: Path, link_base: Path) -> str:
    """The report over every run under ``root``, its plots written to ``figures`` and
    linked relative to ``link_base`` (the folder of the markdown it goes into)."""
    runs = load_runs(root)
    families = families_in(runs)
    plots = plot_metrics(runs, families, figures) if runs else []
    parts = [
        f"Command: `{command}`",
        "",
        "The paper's metrics per family (DIST, JERK, RC: means over episodes; CT, RCT, near "
        "misses: totals). *Events after an appearance*: the CT collisions and near misses "
        "(gap under 0.5 m, ego moving, not from behind) whose other road user the sensor had "
        "not seen, or had seen for at most a second since it appeared; *other seen < 5 s*: "
        "those whose other road user every prediction before the event saw with less than "
        "the teacher's full 5 s of history (partially observed, the paper's case).",
        "",
        metrics_table(runs, families),
        "`pop` − `hivt`, paired by scenario (mean [bootstrap 95 % interval]; McNemar's exact "
        "test on the per-scenario outcome CT > 0):",
        "",
        paired_table(runs, families),
        "The power of that comparison, this run taken as the pilot (McNemar's exact test, "
        "level 0.05, of `pop` colliding 25 % less than `hivt`, the paper's claim):",
        "",
        power_table(runs),
        "`cv` − `hivt`, the loop's sanity check (`cv` should collide most):",
        "",
        paired_table(runs, families, a="cv", b="hivt"),
        "Runs:",
        "",
        run_details(root, runs),
    ]
    parts += [f"![{p.stem}]({os.path.relpath(p, link_base)})" for p in plots]
    return "\n".join(parts) + "\n"


def update_docs(docs: Path, report: str) -> None:
    """Put ``report`` between the markers of ``docs`` (added at the end if missing)."""
    text = docs.read_text() if docs.is_file() else ""
    block = f"{DOCS_BEGIN}\n\n{report}\n{DOCS_END}"
    if DOCS_BEGIN in text and DOCS_END in text:
        head, rest = text.split(DOCS_BEGIN, 1)
        tail = rest.split(DOCS_END, 1)[1]
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    docs.write_text(text)
