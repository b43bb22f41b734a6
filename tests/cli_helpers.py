"""What the in-process CLI tests share: the Typer app under click's runner, and its stderr."""

from __future__ import annotations

from charsim.cli.app import app
from typer.testing import CliRunner, Result

runner = CliRunner()


def invoke(*args: str) -> Result:
    return runner.invoke(app, list(args))


def stderr_of(result: Result) -> str:
    """stderr alone where this click version separates it, else the mixed output."""
    try:
        return result.stderr
    except ValueError:  # click < 8.2 without mix_stderr=False
        return result.output
