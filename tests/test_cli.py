"""The command line itself: help texts, version, global options."""

from __future__ import annotations

import subprocess
import sys

import pytest
from click.testing import CliRunner

from pipelines import __version__
from scattercli.main import COMMANDS, cli


def test_version():
    result = CliRunner().invoke(cli, ["--version"])
    assert result.exit_code == 0 and __version__ in result.output and "scatter-recon" in result.output


def test_top_level_help_lists_every_command():
    result = CliRunner().invoke(cli, ["--help"])
    assert result.exit_code == 0
    for name in COMMANDS:
        assert name in result.output
    for flag in ("--verbose", "--quiet", "--debug", "--version"):
        assert flag in result.output
    # one line of the whole chain, and the chain stage by stage
    assert "scatter-recon run photos/ -o work/" in result.output
    for stage in ("calibrate", "seed", "train", "render", "eval"):
        assert f"scatter-recon {stage} " in result.output, stage


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_has_help_with_an_example(name):
    result = CliRunner().invoke(cli, [name, "--help"])
    assert result.exit_code == 0, result.output
    assert "Example" in result.output and f"scatter-recon {name}" in result.output


def test_unknown_command_is_a_usage_error():
    result = CliRunner().invoke(cli, ["frobnicate"])
    assert result.exit_code == 2 and "No such command" in result.output


def test_console_script_runs_as_a_process():
    # The installed entry point, as a user runs it: one line on stderr, exit 2, no traceback.
    proc = subprocess.run([sys.executable, "-m", "scattercli.main", "calibrate", "/nonexistent/photos", "-o", "/tmp/x"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: /nonexistent/photos: image folder not found"]
    assert proc.stdout == ""
