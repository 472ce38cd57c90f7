"""The click command line: every command's --help, the one-line errors of click's own
checks, and parse_command (what the docker tests read a compose command with)."""

from __future__ import annotations

import re

import click
import pytest

from gimbal_mc.service.cli import main, parse_command

#: every command and its options as the argparse command line had them before the port
#: to click (from its parser, --help aside): the port kept each name
OPTIONS_BEFORE = {
    "": ["--version"],
    "simulate": ["--compare", "--dt", "--dt-out", "--gain", "--json", "--preset", "--reference", "--sensitivity",
                 "--set", "--t-end", "--trajectory"],
    "bench": ["--baseline-samples", "--json", "--preset", "--samples", "--seed", "--threads"],
    "run": ["--chunk", "--out", "--quiet", "--resume"],
    "check": ["--json"],
    "examples": ["--copy", "--force"],
    "summarize": ["--json"],
    "report": [],
    "calibrate": ["--derivative", "--json", "--maxiter", "--objective", "--out", "--popsize", "--quiet", "--seed",
                  "--stick-model", "--v-limit"],
    "paper": ["--levels", "--out", "--samples", "--seed"],
    "gain": [],
    "gain sweep": ["--gains", "--json", "--level", "--out", "--samples", "--seed", "--statistic"],
    "gain lq": ["--json", "--q-beta", "--q-s", "--q-z", "--r"],
    "validity": ["--gains", "--levels", "--out", "--params", "--quiet", "--samples", "--seed", "--set", "--t-end",
                 "--threshold"],
    "serve": ["--data-dir", "--host", "--log-level", "--port", "--scheduler", "--workers"],
    "submit": ["--idempotency-key", "--json", "--poll", "--priority", "--quiet", "--server", "--wait"],
    "status": ["--json", "--poll", "--quiet", "--server", "--wait"],
    "jobs": ["--json", "--limit", "--offset", "--server", "--status"],
    "cancel": ["--json", "--server"],
    "fetch": ["--json", "--out", "--server"],
}
#: the positional arguments, in order
ARGUMENTS_BEFORE = {"": ["COMMAND", "ARGS"], "gain": ["COMMAND", "ARGS"], "run": ["SPEC"], "check": ["SPEC"], "summarize": ["DIR"], "report": ["DIR"],
                    "submit": ["SPEC"], "status": ["ID"], "cancel": ["ID"], "fetch": ["ID"]}


@pytest.mark.parametrize("command", OPTIONS_BEFORE)
def test_every_command_help_exits_0_and_lists_its_options(command, capsys):
    assert main([*command.split(), "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"Usage: gimbal-mc {command}".rstrip() + " ")
    listed = set(re.findall(r"(?<![\w-])--[a-z][a-z-]*", out))
    assert set(OPTIONS_BEFORE[command]) <= listed, sorted(set(OPTIONS_BEFORE[command]) - listed)
    usage = out.splitlines()[0]
    assert re.findall(r"\b[A-Z]{2,}\b", usage.removeprefix("Usage: gimbal-mc"))[1:] == \
        ARGUMENTS_BEFORE.get(command, [])  # [0] is OPTIONS


def test_the_root_help_lists_every_command(capsys):
    assert main(["-h"]) == 0
    out = capsys.readouterr().out
    for command in {c.split()[0] for c in OPTIONS_BEFORE if c}:
        assert re.search(rf"^\s+{command}\s", out, re.M), command


def test_version(capsys):
    assert main(["--version"]) == 0
    assert re.fullmatch(r"gimbal-mc \S+\n", capsys.readouterr().out)


@pytest.mark.parametrize("argv, line", [
    # click's FloatRange lets NaN through (no comparison with NaN is true): ours refuses it
    (["validity", "--t-end", "nan"], "gimbal-mc: error: t-end: got nan (allowed: > 0)"),
    (["simulate", "--gain", "inf"], "gimbal-mc: error: gain: got inf (allowed: a finite number)"),
    (["submit", "x.toml", "--poll", "0"], "gimbal-mc: error: poll: got 0 (allowed: > 0)"),
    (["bench", "--samples", "0"], "gimbal-mc: error: samples: got 0 (allowed: >= 1)"),
    (["run", "x.toml", "--out", "o", "--chunk", "0"], "gimbal-mc: error: chunk: got 0 (allowed: >= 1)"),
    (["simulate", "--sensitivity", "both"],
     "gimbal-mc: error: sensitivity: got 'both' (allowed: plant, closed_loop, none)"),
    (["jobs", "--status", "done"],
     "gimbal-mc: error: status: got 'done' (allowed: accepted, running, successful, failed, dismissed)"),
    (["calibrate", "--derivative", "pid", "--out", "x.toml"],
     "gimbal-mc: error: derivative: got 'pid' (allowed: rate, error)"),
    (["calibrate", "--v-limit", "0", "--out", "x.toml"],
     "gimbal-mc: error: v-limit: got '0' (allowed: 'none' or a voltage > 0)"),
    (["gain", "sweep", "--level", "100"], "gimbal-mc: error: level: got 100 (allowed: >= 0 and < 100)"),
    (["paper", "--out", "x", "--levels", "5,,x"],
     "gimbal-mc: error: levels: not a comma-separated list of numbers: '5,,x' "
     "(allowed: comma-separated, each 0 <= level < 100)"),
    (["fetch", "AAAA"], "gimbal-mc: error: out: required (--out DIR)"),
    (["summarize"], "gimbal-mc: error: dir: required (DIR)"),
    (["bench", "--seed", "1.5"], "gimbal-mc: error: seed: '1.5' is not a valid integer (allowed: >= 0)"),
])
def test_a_click_check_fails_in_one_line_naming_the_field(argv, line, capsys):
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.err == line + "\n" and captured.out == ""


def test_an_unknown_command_or_option_is_one_line_exit_2(capsys):
    assert main(["frobnicate"]) == 2
    assert capsys.readouterr().err == "gimbal-mc: error: No such command 'frobnicate'.\n"
    assert main(["simulate", "--jsn"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gimbal-mc: error: No such option '--jsn'") and "'--json'" in err and err.count("\n") == 1


def test_parse_command_resolves_values_without_running(tmp_path):
    args = parse_command(["serve", "--host", "0.0.0.0", "--port", "8080", "--data-dir", str(tmp_path / "d")])
    assert (args.command, args.host, args.port, args.data_dir) == ("serve", "0.0.0.0", 8080, str(tmp_path / "d"))
    assert args.workers is None and args.log_level == "info"
    assert not (tmp_path / "d").exists()  # nothing ran
    sweep = parse_command(["gain", "sweep", "--gains", "0,1.5"])
    assert sweep.command == "gain sweep" and sweep.gains == [0.0, 1.5] and sweep.level == 25.0
    with pytest.raises(click.UsageError):
        parse_command(["serve", "--no-such-option"])
