"""The inference door: a trained network behind the ``Predictor`` interface.

    predictor = NeuralPredictor.from_checkpoint("pop")          # a shipped model, or a path
    [prediction] = predictor.predict([scene], [np.array([focal])])

Trajectories come back in the scene's world frame, modes sorted by probability.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model.checkpoint import LoadedModel, load_checkpoint, shipped_checkpoint
from model.features import build_features, collate
from model.prediction import Prediction
from model.scene import Scene


class NeuralPredictor:
    def __init__(self, loaded: LoadedModel, threads: int | None = None, batch_size: int = 32):
        self.loaded = loaded
        self.name = loaded.name
        self.network = loaded.network.eval()
        self.batch_size = batch_size
        if threads is not None:
            torch.set_num_threads(threads)

    @classmethod
    def from_checkpoint(
        cls, name_or_path: str | Path, threads: int | None = None
    ) -> NeuralPredictor:
        path = Path(name_or_path)
        if not path.suffix:
            path = shipped_checkpoint(str(name_or_path))
        return cls(load_checkpoint(path), threads=threads)

    @property
    def version(self) -> str:
        return self.loaded.manifest["sha256"][:12]

    def predict(self, scenes: list[Scene], agents: list[np.ndarray]) -> list[Prediction]:
        out: list[Prediction] = []
        for start in range(0, len(scenes), self.batch_size):
            chunk = range(start, min(start + self.batch_size, len(scenes)))
            out.extend(self._predict_batch([scenes[i] for i in chunk], [agents[i] for i in chunk]))
        return out

    @torch.inference_mode()
    def _predict_batch(self, scenes: list[Scene], agents: list[np.ndarray]) -> list[Prediction]:
        feats = [
            build_features(s, np.asarray(a, np.int64), self.loaded.features, with_future=False)
            for s, a in zip(scenes, agents, strict=True)
        ]
        output = self.network(collate(feats))
        loc = output.loc.numpy().astype(np.float64)  # (B, A, K, 60, 2)
        prob = torch.softmax(output.logits, dim=-1).numpy()
        results = []
        for i, (f, wanted) in enumerate(zip(feats, agents, strict=True)):
            n = len(wanted)  # targets come first in the feature's agent order
            heading = f.heading[:n, -1].astype(np.float64)
            c, s = np.cos(heading), np.sin(heading)
            local = loc[i, :n]
            x = c[:, None, None] * local[..., 0] - s[:, None, None] * local[..., 1]
            y = s[:, None, None] * local[..., 0] + c[:, None, None] * local[..., 1]
            world = np.stack([x, y], axis=-1) + (f.position[:n, -1] + f.origin)[:, None, None]
            p = prob[i, :n]
            order = np.argsort(-p, axis=1, kind="stable")
            results.append(
                Prediction(
                    agent_indices=np.asarray(wanted, np.int64),
                    trajectories=np.take_along_axis(world, order[..., None, None], 1).astype(
                        np.float32
                    ),
                    probabilities=np.take_along_axis(p, order, 1).astype(np.float32),
                )
            )
        return results
