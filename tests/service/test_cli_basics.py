"""CLI basics: --version, check, error lines that name the field once, Ctrl-C."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import pytest

from gimbal_mc.service.cli import main

ROOT = Path(__file__).resolve().parents[2]
SPEC = (ROOT / "examples" / "dispersion-25pct.toml").read_text()


def small_spec(tmp_path: Path, n: int, **replace: str) -> Path:
    text = SPEC.replace("n_samples = 10000", f"n_samples = {n}")
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


def test_version_prints_the_installed_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"gimbal-mc {version('gimbal-mc')}"


def test_check_accepts_a_valid_spec_without_running_it(tmp_path, capsys):
    path = small_spec(tmp_path, 37)
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "valid" in out and "37 samples" in out
    assert [p for p in tmp_path.iterdir() if p != path] == []  # nothing written


def test_check_names_a_misspelt_parameter_once_and_suggests(tmp_path, capsys):
    path = small_spec(tmp_path, 10, **{"T_C = {": "T_CC = {"})
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("dispersions.T_CC:") == 1, err
    assert "did you mean 'dispersions.T_C'?" in err


def test_check_suggests_a_misspelt_top_level_field(tmp_path, capsys):
    path = small_spec(tmp_path, 10, **{'sampler = "random"': 'smapler = "random"'})
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "smapler:" in err and "did you mean 'sampler'?" in err


def test_a_spec_that_is_not_utf8_is_a_usage_error(tmp_path, capsys):
    path = tmp_path / "spec.toml"
    path.write_bytes(b'name = "\xff\xfe"\n')
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "not UTF-8" in err and "Traceback" not in err


@pytest.mark.slow
def test_sigint_prints_one_line_and_resume_is_bitwise_equal(tmp_path):
    """Ctrl-C during `gimbal-mc run`: one line on stderr, exit 130, the finished chunks kept;
    --resume then completes the campaign to the same bytes as an uninterrupted run."""
    spec = small_spec(tmp_path, 3000)
    chunk = "100"  # 30 chunks: the interrupt lands after the first and long before the last
    whole, part = tmp_path / "whole", tmp_path / "part"
    cmd = [sys.executable, "-m", "gimbal_mc.service.cli", "run", str(spec), "--chunk", chunk, "--out"]
    done = subprocess.run([*cmd, str(whole), "--quiet"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr

    proc = subprocess.Popen([*cmd, str(part)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    parts = part / "parts"
    deadline = time.monotonic() + 300
    while not (parts.is_dir() and any(parts.glob("runs-*.parquet"))):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    m = re.fullmatch(r"interrupted: (\d+) of 30 chunks saved; rerun with --resume", lines[0])
    assert m and 1 <= int(m[1]) < 30, lines[0]
    assert "Traceback" not in out
    assert not (part / "runs.parquet").exists()

    resumed = subprocess.run([*cmd, str(part), "--resume", "--quiet"], capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    results = sorted(p.name for p in whole.glob("*.parquet"))
    assert "runs.parquet" in results
    for name in results:
        assert (part / name).read_bytes() == (whole / name).read_bytes(), name
