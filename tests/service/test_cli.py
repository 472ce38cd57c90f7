"""The gimbal-mc command line, in-process through main() and as a subprocess."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from gimbal_mc.engine.metrics import METRIC_NAMES
from gimbal_mc.engine.params import load_preset
from gimbal_mc.service.cli import main

ROOT = Path(__file__).resolve().parents[2]


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "gimbal_mc.service.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=timeout)


def test_simulate_json_nominal_in_process(capsys):
    assert main(["simulate", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(METRIC_NAMES) <= doc.keys()
    assert doc["status"] == "ok"
    assert doc["parameters"]["K_s"] == load_preset("paper").K_s
    assert doc["options"]["t_end_s"] == 150.0
    assert doc["options"]["v_limit_V"] is None  # infinity (no limit) is written as null
    assert 0 < doc["overshoot_pct"] < 100


def test_simulate_json_subprocess():
    proc = run_cli("simulate", "--json", "--gain", "0", "--set", "T_C=7", "--set", "derivative=error")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert set(METRIC_NAMES) <= doc.keys() and doc["status"] == "ok"
    assert doc["parameters"]["K_s"] == 0.0 and doc["parameters"]["T_C"] == 7.0
    assert doc["options"]["derivative"] == "error"


def test_simulate_compare_json(capsys):
    assert main(["simulate", "--compare", "--json", "--t-end", "20"]) == 0
    runs = json.loads(capsys.readouterr().out)["compare"]
    assert [r["label"] for r in runs] == ["W/O", "W"]
    assert [r["parameters"]["K_s"] for r in runs] == [0.0, load_preset("paper").K_s]


def test_simulate_table(capsys):
    assert main(["simulate", "--compare", "--t-end", "20"]) == 0
    out = capsys.readouterr().out
    assert "overshoot_pct" in out and "W/O" in out


def test_set_out_of_range_subprocess():
    proc = run_cli("simulate", "--set", "J_A=-1")
    assert proc.returncode == 2
    assert "J_A" in proc.stderr and "> 0" in proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("setting, field", [
    ("J_A=-1", "J_A"), ("nope=1", "nope"), ("K_V=abc", "K_V"), ("v_limit_V=-5", "v_limit_V"),
    ("derivative=sideways", "derivative"), ("max_events=x", "max_events"), ("J_A", "--set"),
    ("stuck_leaps=maybe", "stuck_leaps"),
])
def test_bad_set_exits_2(capsys, setting, field):
    assert main(["simulate", "--set", setting]) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_unknown_name_subprocess():
    proc = run_cli("simulate", "--set", "nope=1")
    assert proc.returncode == 2 and "nope" in proc.stderr and "Traceback" not in proc.stderr


def test_argparse_errors_exit_2(capsys):
    assert main(["simulate", "--gain", "x"]) == 2
    assert main(["frobnicate"]) == 2
    assert main(["simulate", "--t-end", "-1"]) == 2
    assert "t_end_s" in capsys.readouterr().err


def test_trajectory_parquet(tmp_path, capsys):
    path = tmp_path / "x.parquet"
    assert main(["simulate", "--t-end", "10", "--trajectory", str(path)]) == 0
    df = pd.read_parquet(path)
    assert {"t_s", "beta_rad"} <= set(df.columns)
    assert len(df) == 101 and math.isclose(df["t_s"].iloc[-1], 10.0)
    assert "dbeta_dot_dK_V" in df.columns  # plant sensitivities by default


def test_bench_json():
    proc = run_cli("bench", "--samples", "20", "--baseline-samples", "1", "--json", timeout=300)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["fast_paired_runs_per_s"] > 0
    assert doc["baseline_paired_runs_per_s"] > 0
    assert doc["speedup"] > 0
    assert doc["threads"] >= 1 and doc["machine"]["cpu_count"] >= 1
    # CPU time per paired run, both sides, and the baseline on as many processes as threads
    assert doc["fast_cpu_ms_per_paired_run"] > 0 and doc["baseline_cpu_ms_per_paired_run"] > 0
    assert doc["baseline_processes"] == doc["threads"]
    assert doc["cpu_speedup"] == pytest.approx(doc["baseline_cpu_ms_per_paired_run"] / doc["fast_cpu_ms_per_paired_run"])
    assert doc["max_abs_overshoot_diff_pct"] < 0.5
    # the shared machine's load while the fast engine was timed (Linux: /proc/stat)
    load = doc["fast_contention"]
    if sys.platform.startswith("linux"):
        assert set(load) == {"other_processes_cores", "stolen_cores"}
        # (a 20-sample run lasts a few clock ticks of /proc/stat: only the signs are sure)
        assert all(math.isfinite(v) and v >= 0.0 for v in load.values())
    else:
        assert load is None
