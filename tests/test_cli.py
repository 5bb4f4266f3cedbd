import subprocess
import sys

import pytest

from gausstr.cli import COMMANDS, main

REQUIRED = ["demo", "synth", "train", "eval", "predict", "query", "viz", "prepare", "bench"]


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "gausstr", "--help"], capture_output=True,
                         text=True, check=True).stdout
    for name in REQUIRED:
        assert name in out
        assert name in COMMANDS


def test_bad_config_key_is_named_before_anything_else(capsys):
    rc = main(["train", "--config", "demo", "--set", "model.no_such_key=1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "model.no_such_key" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("cmd", ["train", "eval", "viz", "demo"])
def test_every_config_command_validates(cmd, capsys):
    rc = main([cmd, "--config", "demo", "--set", "data.bogus=1"])
    assert rc == 2
    assert "data.bogus" in capsys.readouterr().err


def test_missing_config_file(capsys):
    assert main(["train", "--config", "/nonexistent/x.yaml"]) == 2
    assert "/nonexistent/x.yaml" in capsys.readouterr().err


def test_every_handler_exists():
    """Each subcommand's handler (and each prepare step's main) imports and is callable."""
    import importlib

    from gausstr.cli import _handler
    from gausstr.prepare import STEPS

    for name in COMMANDS:
        assert callable(_handler(name)), name
    for step, (mod, _) in STEPS.items():
        assert callable(importlib.import_module(f"gausstr.prepare.{mod}").main), step
