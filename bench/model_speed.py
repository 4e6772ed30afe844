"""Model speed on this machine: forward latency against agents and history length, plain
eager PyTorch against the served TorchScript trace, the gain from batching scenes, FLOPs per
standard scene and the fraction of one core's measured matmul peak that the model reaches.

    .venv/bin/python bench/model_speed.py [--model pop] [--threads 1] [--repeats 30]

Every number is a median over ``--repeats`` timed calls after warm-up, on ``--threads``
intra-op threads (the service's default is one).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scenes import scene, targets  # noqa: E402

from pop.model.features import build_features, collate  # noqa: E402
from pop.model.predictor import NeuralPredictor  # noqa: E402


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return statistics.median(times) * 1000


def matmul_peak_gflops(n: int = 2048, repeats: int = 5) -> float:
    """float32 GFLOP/s of an n×n matmul on the current thread count (the best of repeats)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    return 2 * n**3 / best / 1e9


def _timed(fn: Callable[[], object]) -> float:
    started = time.perf_counter()
    fn()
    return time.perf_counter() - started


def table(header: list[str], rows: list[list[object]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="pop")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    fast = NeuralPredictor.from_checkpoint(args.model, threads=args.threads)
    plain = NeuralPredictor.from_checkpoint(args.model, threads=args.threads, jit=False)
    config = fast.loaded.features
    r = args.repeats
    print(f"model {args.model} {fast.version}, torch {torch.__version__}, {args.threads} thread(s)")

    print("\nForward latency (ms, one scene, 100 lanes; network only / whole predict call)\n")
    rows = []
    for agents in (8, 32, 128):
        for history in (1, 10, 50):
            s = scene(agents, history, 100)
            t = targets(s)
            batch = collate([build_features(s, t, config, with_future=False)])
            with torch.inference_mode():
                eager = median_ms(lambda b=batch: plain.network(b), r)
                traced = median_ms(lambda b=batch: fast.forward(b), r)
            total = median_ms(lambda s=s, t=t: fast.predict([s], [t]), r)
            rows.append(
                [agents, history, f"{eager:.2f}", f"{traced:.2f}", f"{eager / traced:.2f}×",
                 f"{total:.2f}"]
            )  # fmt: skip
    print(table(["agents", "history", "eager", "TorchScript", "speed-up", "predict()"], rows))

    print("\nBatching, standard scene (32 agents, 50 steps, 100 lanes): predict() per scene\n")
    s = scene()
    t = targets(s)
    rows = []
    one = None
    for size in (1, 2, 4, 8, 16, 32):
        per = median_ms(lambda n=size: fast.predict([s] * n, [t] * n), max(r // 3, 5)) / size
        one = one or per
        rows.append([size, f"{per:.2f}", f"{one / per:.2f}×", f"{1000 / per:.0f}"])
    print(table(["scenes per call", "ms per scene", "gain", "scenes/s"], rows))

    batch = collate([build_features(s, t, config, with_future=False)])
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        plain.network(batch)
    flops = counter.get_total_flops()
    with torch.inference_mode():
        forward_ms = median_ms(lambda: fast.forward(batch), r)
    torch.set_num_threads(1)
    peak = matmul_peak_gflops()
    torch.set_num_threads(args.threads)
    reached = flops / (forward_ms / 1000) / 1e9
    print("\nCompute, standard scene\n")
    print(
        table(
            ["FLOPs per scene (matmul-type ops)", "forward (ms)", "GFLOP/s reached",
             "1-thread matmul peak (GFLOP/s)", "fraction of peak"],
            [[f"{flops / 1e6:.1f} M", f"{forward_ms:.2f}", f"{reached:.2f}", f"{peak:.1f}",
              f"{reached / peak:.1%}"]],
        )
    )  # fmt: skip


if __name__ == "__main__":
    main()
