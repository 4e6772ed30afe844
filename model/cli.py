"""The ``pop`` command: ``pop data build|stats|show``."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

DEFAULT_DATA_DIR = "data"  # relative to the working directory; ignored by git


def default_data_dir() -> Path:
    return Path(os.environ.get("POP_DATA_DIR", DEFAULT_DATA_DIR))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="pop", description="POP prediction service")
    commands = parser.add_subparsers(dest="command", required=True)

    data = commands.add_parser("data", help="build, inspect and render datasets")
    data_commands = data.add_subparsers(dest="data_command", required=True)
    data_dir_help = "dataset directory (default: $POP_DATA_DIR or ./data)"

    build = data_commands.add_parser("build", help="simulate SUMO runs and cut scenes")
    build.add_argument("--data-dir", type=Path, default=None, help=data_dir_help)
    build.add_argument("--plan", choices=["full", "tiny"], default="full")
    build.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    build.set_defaults(handler=_data_build)

    stats = data_commands.add_parser("stats", help="per-split statistics and a PNG plot")
    stats.add_argument("--data-dir", type=Path, default=None, help=data_dir_help)
    stats.add_argument("--splits", nargs="+", default=["train", "val", "test"])
    stats.add_argument("--plot", type=Path, default=None,
                       help="PNG of the history-length distribution "
                            "(default: <data-dir>/history_lengths.png)")  # fmt: skip
    stats.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    stats.set_defaults(handler=_data_stats)

    show = data_commands.add_parser("show", help="render one scene to PNG")
    show.add_argument(
        "scene",
        help="an Argoverse 2 scenario folder or parquet, a CommonRoad .xml, "
        "or SPLIT:INDEX of the built SUMO dataset (e.g. test:17)",
    )
    show.add_argument("-o", "--output", type=Path, default=None, help="PNG path")
    show.add_argument("--data-dir", type=Path, default=None, help=data_dir_help)
    show.set_defaults(handler=_data_show)

    args = parser.parse_args(argv)
    return int(args.handler(args) or 0)


def _data_build(args: argparse.Namespace) -> int:
    from model.data.sumo.build import PLANS, build_dataset

    data_dir = args.data_dir or default_data_dir()
    started = time.time()
    manifests = build_dataset(data_dir, PLANS[args.plan](), workers=args.workers)
    elapsed = time.time() - started
    for split, m in manifests.items():
        per_scene = m["bytes"] / max(m["scenes"], 1)
        print(f"{split:5s} {m['scenes']:7d} scenes  {m['bytes'] / 1e6:8.1f} MB  "
              f"{per_scene / 1e3:6.1f} kB/scene  networks: {', '.join(m['networks'])}")  # fmt: skip
    print(f"built in {elapsed:.0f} s into {data_dir}")
    return 0


def _data_stats(args: argparse.Namespace) -> int:
    from model.data.stats import dataset_stats, format_table, plot_history_lengths

    data_dir = args.data_dir or default_data_dir()
    stats = dataset_stats(data_dir, args.splits)
    table = format_table(stats)
    print(table)
    plot = args.plot or data_dir / "history_lengths.png"
    plot_history_lengths(stats, plot)
    print(f"plot: {plot}")
    if args.markdown:
        args.markdown.write_text(table + "\n")
    return 0


def _data_show(args: argparse.Namespace) -> int:
    from model.data.render import render_scene

    scene = load_scene_spec(args.scene, args.data_dir or default_data_dir())
    output = args.output or Path(f"{scene.scene_id}.png")
    render_scene(scene, output)
    print(f"{scene.source} scene {scene.scene_id}: {len(scene.agents)} agents, "
          f"{len(scene.lanes)} lanes -> {output}")  # fmt: skip
    return 0


def load_scene_spec(spec: str, data_dir: Path):  # noqa: ANN201 (a Scene; imported lazily)
    """A scene from a path (AV2 folder/parquet, CommonRoad XML) or ``SPLIT:INDEX``."""
    path = Path(spec)
    if path.exists():
        if path.suffix == ".xml":
            from model.data.commonroad import load_commonroad

            return load_commonroad(path)
        from model.data.av2 import load_av2_scenario

        return load_av2_scenario(path)
    split, sep, index = spec.partition(":")
    if sep and index.isdigit():
        from model.data.store import SplitReader

        return SplitReader(data_dir, split)[int(index)]
    raise SystemExit(f"pop data show: {spec!r} is neither an existing file nor SPLIT:INDEX")


if __name__ == "__main__":
    sys.exit(main())
