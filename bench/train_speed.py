"""Training throughput (scenes per second) of each stage on synthetic batches.

    .venv/bin/python bench/train_speed.py [--steps 5] [--batch-size 32] [--threads 1]

The data set in data/ is not in the repository, so the scenes are synthetic (bench/scenes.py:
32 agents with 50 history and 60 future steps, 100 lanes), through the real training path:
``pop.model.train.prepare_batch`` (observation masking, features, reconstruction targets, the
teacher's view) → ``compute_losses`` → backward → gradient clipping → AdamW, with the shipped
preset's network (hidden 64). Stage ``pop`` distils from the shipped ``hivt`` checkpoint.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_speed import table  # noqa: E402
from scenes import scene  # noqa: E402

from pop.model.checkpoint import load_checkpoint, shipped_checkpoint  # noqa: E402
from pop.model.network import TrajectoryNetwork  # noqa: E402
from pop.model.train import STAGES, compute_losses, param_groups, prepare_batch, preset  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pool = [scene(32, 50, 100, seed=i, future=True) for i in range(args.batch_size * 2)]
    rows = []
    for stage in STAGES:
        config = replace(preset(stage, "shipped"), batch_size=args.batch_size)
        torch.manual_seed(0)
        net = TrajectoryNetwork(config.network).train()
        teacher = None
        if stage == "pop":
            teacher = load_checkpoint(shipped_checkpoint("hivt")).network.eval()
            for p in teacher.parameters():
                p.requires_grad_(False)
        opt = torch.optim.AdamW(param_groups(net, config.weight_decay), lr=config.lr)
        rng = np.random.default_rng(0)
        prep, step = [], []
        for i in range(args.steps + 1):
            scenes = [pool[(i * args.batch_size + j) % len(pool)] for j in range(args.batch_size)]
            started = time.perf_counter()
            batch, teacher_batch = prepare_batch(scenes, config, rng, teacher is not None)
            prepared = time.perf_counter()
            losses = compute_losses(net, batch, config, teacher, teacher_batch)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            done = time.perf_counter()
            if i:  # the first step warms up
                prep.append(prepared - started)
                step.append(done - prepared)
        p, s = statistics.median(prep), statistics.median(step)
        rows.append([stage, f"{p * 1000:.0f}", f"{s * 1000:.0f}",
                     f"{args.batch_size / (p + s):.1f}"])  # fmt: skip
    print(f"\nTraining, synthetic scenes, batch {args.batch_size}, {args.threads} thread(s), "
          f"median of {args.steps} steps\n")  # fmt: skip
    print(table(["stage", "batch preparation (ms)", "model step (ms)", "scenes/s"], rows))


if __name__ == "__main__":
    main()
