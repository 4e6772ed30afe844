"""The evaluation harness on the real AV2 fixtures and on synthetic scenes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from model.baselines import ConstantVelocityPredictor
from model.data.av2 import load_av2_scenario
from model.evaluate import (
    DEFAULT_LENGTHS,
    KEPT_SECTIONS_MARKER,
    OBSERVATION_LENGTHS,
    RANDOM,
    EvaluationResults,
    evaluate,
    format_results_markdown,
    plot_min_ade,
    results_to_dict,
    write_results_markdown,
)
from model.prediction import Prediction
from model.scene import CURRENT_STEP, NUM_FUTURE, NUM_STEPS, TIME_STEP, Agents, LaneGraph, Scene

AV2 = Path(__file__).parent / "fixtures" / "av2"
OBSERVED_ONLY = "0a0af725-fbc3-41de-b969-3be718f694e2"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ORACLE_PROBS = np.array([0.3, 0.2, 0.15, 0.15, 0.1, 0.1], np.float32)


class Oracle:
    """Six modes: five wrong by 5+ m, and the recorded future as the least probable one."""

    name = "oracle"

    def predict(self, scenes: list[Scene], agents: list[np.ndarray]) -> list[Prediction]:
        out = []
        for scene, rows in zip(scenes, agents, strict=True):
            start = scene.current_step + 1
            future = scene.agents.position[rows, start : start + NUM_FUTURE]
            offsets = np.array([[0, 5], [0, 6], [0, 7], [0, 8], [0, 9], [0, 0]], np.float32)
            modes = future[:, None] + offsets[None, :, None]
            probs = np.tile(ORACLE_PROBS, (len(rows), 1))
            out.append(Prediction(np.asarray(rows), modes.astype(np.float32), probs))
        return out


class Recorder(ConstantVelocityPredictor):
    """Constant velocity, remembering what it was shown."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.seen: list[tuple[str, bytes]] = []

    def predict(self, scenes: list[Scene], agents: list[np.ndarray]) -> list[Prediction]:
        self.seen += [(s.scene_id, np.packbits(s.agents.valid).tobytes()) for s in scenes]
        return super().predict(scenes, agents)


@pytest.fixture(scope="module")
def av2_scenes() -> list[Scene]:
    return [load_av2_scenario(p) for p in sorted(AV2.iterdir()) if p.is_dir()]


def _synthetic(name: str, velocity: tuple[float, float], focal: int = 0) -> Scene:
    agents = Agents.empty(2)
    agents.ids = ["a", "b"]
    t = np.arange(NUM_STEPS) * TIME_STEP
    for i, offset in enumerate((0.0, 4.0)):
        agents.position[i] = np.array([offset, 10.0]) + np.array(velocity) * t[:, None]
        agents.velocity[i] = velocity
    agents.valid[:] = True
    return Scene(name, "sumo", "testville", agents, LaneGraph.empty(), focal_index=focal)


def _synthetic_scenes() -> list[Scene]:
    scenes = [_synthetic(f"s{i}", (float(i), 1.0 - i)) for i in range(4)]
    scenes[2].agents.valid[0, CURRENT_STEP + 21 :] = False  # a short future still counts
    scenes.append(_synthetic("no-focal", (1.0, 0.0), focal=-1))
    scenes.append(_synthetic("no-future", (1.0, 0.0)))
    scenes[-1].agents.valid[0, CURRENT_STEP + 1 :] = False
    return scenes


def _av2(scenes: list[Scene]) -> EvaluationResults:
    return evaluate(
        [ConstantVelocityPredictor(), Oracle()],
        scenes,
        batch_size=2,
        seed=7,
        dataset="Argoverse 2 (real, 3 scenes)",
        progress=False,
    )


def test_av2_oracle_and_counts(av2_scenes: list[Scene]) -> None:
    results = _av2(av2_scenes)
    assert results.scenes == 3
    assert results.skipped == {"focal agent has no future": 1}
    assert results.lengths == list(DEFAULT_LENGTHS)
    for k in results.lengths:
        assert results.counts["oracle"][k] == 3
        assert results.counts["constant-velocity"][k] == 3
        assert results.metric("oracle", k, "minADE6") == pytest.approx(0.0, abs=1e-6)
        assert results.metric("oracle", k, "minFDE6") == pytest.approx(0.0, abs=1e-6)
        assert results.metric("oracle", k, "minADE1") == pytest.approx(5.0, abs=1e-4)
        assert results.metric("oracle", k, "MR6") == 0.0
        assert results.metric("oracle", k, "brier-minFDE6") == pytest.approx(0.81, abs=1e-6)
        cv = results.metrics["constant-velocity"][k]
        assert all(math.isfinite(v) for v in cv.values())
        assert cv["minADE6"] == cv["minADE1"]  # one mode: K=6 is K=1
        assert 0.0 < cv["minADE6"] < cv["minFDE6"]


def test_masks_are_shared_seeded_and_applied(av2_scenes: list[Scene]) -> None:
    def run(seed: int, batch_size: int) -> tuple[Recorder, Recorder, EvaluationResults]:
        first, second = Recorder("first"), Recorder("second")
        res = evaluate(
            [first, second], av2_scenes, [1, 10, RANDOM], batch_size, seed, progress=False
        )
        return first, second, res

    first, second, results = run(seed=3, batch_size=2)
    assert first.seen == second.seen  # every predictor sees the same masked scenes
    assert OBSERVED_ONLY not in {scene_id for scene_id, _ in first.seen}
    again, _, same = run(seed=3, batch_size=1)
    # deterministic whatever the batch size (only the call order changes)
    assert sorted(again.seen) == sorted(first.seen)
    assert results.metrics == same.metrics
    other, _, _ = run(seed=4, batch_size=2)
    assert len(other.seen) == len(first.seen) == 3 * 3
    # the seed moves the random masks only: the 3 scenes x lengths 1 and 10 are unchanged
    shared = [v for v in other.seen if v in set(first.seen)]
    assert len(shared) == 3 * 2


def test_observation_length_is_what_the_predictor_sees(av2_scenes: list[Scene]) -> None:
    visible: dict[int, list[int]] = {}

    class Probe(ConstantVelocityPredictor):
        name = "probe"

        def predict(self, scenes: list[Scene], agents: list[np.ndarray]) -> list[Prediction]:
            for scene, rows in zip(scenes, agents, strict=True):
                history = scene.agents.valid[rows[0], : scene.current_step + 1]
                visible.setdefault(int(history.sum()), []).append(int(history[-1]))
                assert scene.agents.valid[rows[0], scene.current_step + 1 :].any()
            return super().predict(scenes, agents)

    evaluate([Probe()], av2_scenes, OBSERVATION_LENGTHS, batch_size=4, progress=False)
    # the three focal tracks are complete: exactly k steps, the current one included
    assert sorted(visible) == list(OBSERVATION_LENGTHS)
    assert all(v == [1, 1, 1] for v in visible.values())


def test_synthetic_scenes_callable_source() -> None:
    scenes = _synthetic_scenes()
    results = evaluate(
        [ConstantVelocityPredictor(), Oracle()],
        lambda: iter(scenes),
        batch_size=3,
        dataset="synthetic",
        progress=False,
    )
    assert results.scenes == 4
    assert results.skipped == {"no focal agent": 1, "focal agent has no future": 1}
    for k in results.lengths:
        assert results.counts["constant-velocity"][k] == 4
        for name in ("minADE6", "minFDE6", "minADE1", "MR6"):
            assert results.metric("constant-velocity", k, name) == pytest.approx(0.0, abs=1e-4)
            assert results.metric("oracle", k, name.replace("ADE1", "ADE6")) == pytest.approx(
                0.0, abs=1e-4
            )


def test_markdown_json_and_plot(av2_scenes: list[Scene], tmp_path: Path) -> None:
    real = _av2(av2_scenes)
    synthetic = evaluate(
        [ConstantVelocityPredictor(), Oracle()],
        _synthetic_scenes(),
        dataset="synthetic",
        progress=False,
    )
    path = tmp_path / "docs" / "results.md"
    header = ["command: `pop eval`", "checkpoint sha256: abc123"]
    write_results_markdown([synthetic, real], path, header)
    text = path.read_text()
    assert text == format_results_markdown([synthetic, real], header)
    assert "- command: `pop eval`" in text and "- checkpoint sha256: abc123" in text
    assert text.index("## synthetic") < text.index("## Argoverse 2 (real, 3 scenes)")
    lines = text.splitlines()
    columns = "| Model | 1 | 2 | 5 | 10 | 20 | 30 | 40 | 50 | random |"
    assert lines.count(columns) == 2
    oracle_row = "| oracle | " + " | ".join(["0.00/0.00"] * 9) + " |"
    assert lines.count(oracle_row) == 2
    assert sum(line.startswith("| constant-velocity | ") for line in lines) == 2 * (1 + 9)
    full = "| Model | Observed steps | minADE1 | minFDE1 | minADE6 | minFDE6 | MR6 | "
    assert sum(line.startswith(full) for line in lines) == 2
    assert "| oracle | random | 5.00 | 5.00 | 0.00 | 0.00 | 0.000 | 0.81 | 3 |" in lines
    # a section another command wrote below the marker survives a new evaluation
    kept = "## Closed loop\n\n| model | DIST |\n"
    path.write_text(text + "\n" + KEPT_SECTIONS_MARKER + "\n\n" + kept)
    write_results_markdown([synthetic, real], path, header)
    again = path.read_text()
    assert again.startswith(text.rstrip("\n")) and again.endswith(
        KEPT_SECTIONS_MARKER + "\n\n" + kept
    )

    summary = results_to_dict(real)
    json.dumps(summary, allow_nan=False)
    assert summary["metrics"]["oracle"]["50"]["count"] == 3
    assert summary["metrics"]["oracle"][RANDOM]["minFDE6"] == pytest.approx(0.0, abs=1e-6)
    empty = evaluate([Oracle()], [], [1], progress=False)
    assert results_to_dict(empty)["metrics"]["oracle"]["1"]["minADE6"] is None

    png = tmp_path / "plots" / "min_ade.png"
    plot_min_ade([synthetic, real], png)
    assert png.read_bytes()[:8] == PNG_MAGIC
