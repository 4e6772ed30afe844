"""``pop``: ``pop data|train|curves|ablation|eval`` (``model.cli``) and ``pop serve``
(``service.cli``). Heavy imports wait until a command runs."""

from __future__ import annotations

import argparse

from model.cli import add_commands
from service.cli import add_serve_command


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pop", description="POP prediction service")
    commands = parser.add_subparsers(dest="command", required=True)
    add_commands(commands)
    add_serve_command(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.handler(args) or 0)
