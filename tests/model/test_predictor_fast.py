"""The optimised inference path (a frozen TorchScript trace of the network) predicts what the
plain eager network predicts, on real and synthetic scenes, alone and batched."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from pop.model.predictor import NeuralPredictor, example_batch
from pop.model.scene import CURRENT_STEP
from tests.helpers.paths import REPO

sys.path.insert(0, str(REPO / "bench"))
from scenes import scene as synthetic_scene  # noqa: E402


@pytest.fixture(scope="module", params=["hivt", "pop"])
def pair(request, checkpoint_dir):
    name = request.param
    path = checkpoint_dir / f"{name}.pt" if checkpoint_dir else name
    return NeuralPredictor.from_checkpoint(path), NeuralPredictor.from_checkpoint(path, jit=False)


@pytest.mark.parametrize("sizes", [(1, 1, 1), (1, 32, 192), (4, 7, 1), (3, 40, 60), (16, 32, 192)])
def test_the_trace_gives_the_eager_outputs_at_any_size(pair, sizes) -> None:
    fast, plain = pair
    batch = example_batch(*sizes, seed=sum(sizes))
    batch.agent_mask[0, sizes[1] // 2 :] = False  # padded agents, as collate makes them
    with torch.inference_mode():
        loc, logits = fast.forward(batch)
        ref = plain.network(batch)
    torch.testing.assert_close(loc, ref.loc, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(logits, ref.logits, atol=1e-5, rtol=1e-5)


def test_fast_predictions_match_plain_ones(pair, av2_scene) -> None:
    fast, plain = pair
    scenes = [
        av2_scene,
        synthetic_scene(32, 50, 100),
        synthetic_scene(8, 1, 0, seed=1),
        synthetic_scene(64, 10, 30, seed=2),
        synthetic_scene(150, 20, 100, seed=3),  # cut into blocks
    ]
    targets = [np.flatnonzero(s.agents.valid[:, CURRENT_STEP]) for s in scenes]
    batched = fast.predict(scenes, targets)
    for i, (s, t) in enumerate(zip(scenes, targets, strict=True)):
        [one_fast] = fast.predict([s], [t])
        [one_plain] = plain.predict([s], [t])
        for got in (one_fast, batched[i]):
            np.testing.assert_array_equal(got.agent_indices, one_plain.agent_indices)
            np.testing.assert_allclose(got.trajectories, one_plain.trajectories, atol=1e-3)
            np.testing.assert_allclose(got.probabilities, one_plain.probabilities, atol=1e-5)
