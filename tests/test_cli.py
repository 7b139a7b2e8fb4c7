"""The command line's contract (DESIGN.md): subcommands, flags, exit codes."""

from __future__ import annotations

import subprocess
import sys

import pytest

from companion.cli import build_parser


def test_run_flags_and_verbose_on_either_side():
    p = build_parser()
    a = p.parse_args(["run", "--config", "c.toml", "--source", "camera:0", "--mavlink",
                      "/dev/ttyACM0,115200", "--tlog", "x.tlog"])
    assert (a.config, a.source, a.mavlink, a.tlog) == ("c.toml", "camera:0",
                                                       "/dev/ttyACM0,115200", "x.tlog")
    assert p.parse_args(["-v", "run"]).verbose and p.parse_args(["run", "-v"]).verbose
    assert not p.parse_args(["run"]).verbose


def test_replay_needs_config_and_csv():
    p = build_parser()
    with pytest.raises(SystemExit):
        p.parse_args(["replay", "v.avi"])
    a = p.parse_args(["replay", "v.avi", "--config", "c.toml", "--csv", "o.csv"])
    assert (a.video, a.config, a.csv, a.tlog) == ("v.avi", "c.toml", "o.csv", None)


@pytest.mark.parametrize("sub", ["run", "replay", "simulate", "check-config", "bench",
                                 "setup-autopilot"])
def test_every_subcommand_has_help(sub):
    r = subprocess.run([sys.executable, "-m", "companion", sub, "--help"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "usage:" in r.stdout


def test_unknown_scenario_exits_2():
    r = subprocess.run([sys.executable, "-m", "companion", "simulate", "--scenario", "nope",
                        "--out", "/nonexistent"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "nope" in r.stderr
