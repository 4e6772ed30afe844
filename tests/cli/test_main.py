"""The umbrella ``pop`` command: every command of the model and the service under one
parser, the console script and ``python -m pop.cli`` alike."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pop.cli.main import build_parser
from pop.model.cli import main as model_main
from pop.service.cli import serve_main

MODEL_COMMANDS = {"data", "train", "curves", "ablation", "export", "eval"}


def commands(parser) -> set[str]:
    [sub] = [a for a in parser._actions if a.dest == "command"]
    return set(sub.choices)


def test_pop_has_the_model_commands_and_serve() -> None:
    parser = build_parser()
    assert commands(parser) == MODEL_COMMANDS | {"serve"}
    args = parser.parse_args(["serve", "--port", "9", "--default-model", "ab"])
    assert args.handler is serve_main and args.port == 9 and args.default_model == "ab"
    args = parser.parse_args(["data", "stats", "--splits", "val"])
    assert args.splits == ["val"] and callable(args.handler)


def test_the_model_alone_has_no_serve(capsys) -> None:
    with pytest.raises(SystemExit) as exited:
        model_main(["serve"])
    assert exited.value.code == 2  # argparse: an invalid choice
    assert "invalid choice: 'serve'" in capsys.readouterr().err


def test_the_console_script_and_the_module_run_the_same_parser() -> None:
    pop = shutil.which("pop", path=str(Path(sys.executable).parent))
    assert pop is not None, "the pop console script is not installed in this environment"
    for cmd in ([pop, "--help"], [sys.executable, "-m", "pop.cli", "--help"]):
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        for name in MODEL_COMMANDS | {"serve"}:
            assert name in done.stdout


def test_a_command_whose_extra_is_missing_says_which(monkeypatch, capsys) -> None:
    """``pop data|train|...`` on a server installed without ``[sim]`` or ``[train]``: the
    command's import fails, and ``pop`` names the extra instead of a traceback."""
    import argparse

    import pop.cli.main as main_module

    def parser_whose_data_needs(module: str):
        def handler(args) -> int:
            raise ModuleNotFoundError(f"No module named {module!r}", name=module)

        parser = argparse.ArgumentParser(prog="pop")
        parser.add_subparsers(dest="command").add_parser("data").set_defaults(handler=handler)
        return parser

    monkeypatch.setattr(main_module, "build_parser", lambda: parser_whose_data_needs("sumolib"))
    assert main_module.main(["data"]) == 2
    err = capsys.readouterr().err
    assert "pop data: needs sumolib" in err and "'pop-prediction-service[sim]'" in err
    monkeypatch.setattr(main_module, "build_parser", lambda: parser_whose_data_needs("mpl_x"))
    with pytest.raises(ModuleNotFoundError):  # a module no extra brings: a bug, its traceback
        main_module.main(["data"])
