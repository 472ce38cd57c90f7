"""benchmarks/peer_numbalsoda.py without numbalsoda: its pure-Python helpers, and the exit
code 2 with the install hint when numbalsoda cannot be imported (the peer itself needs
numbalsoda and gfortran, so it is not run here)."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("peer_numbalsoda_under_test", ROOT / "benchmarks" / "peer_numbalsoda.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


peer = _load()


def test_exit_code_2_and_install_hint_without_numbalsoda(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "numbalsoda", None)  # import numbalsoda now raises ImportError
    assert peer.main(["--samples", "2", "--accuracy-samples", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "pip install '.[peers]'" in err and "gfortran" in err


def test_abs_error_nan_rules():
    assert peer.abs_error(1.0, 1.5) == 0.5
    assert peer.abs_error(math.nan, math.nan) == 0.0  # both unsettled: they agree
    assert peer.abs_error(math.nan, 3.0) == math.inf
    assert peer.abs_error(3.0, math.nan) == math.inf


def test_accuracy_summary():
    ref = [{"overshoot_pct": 10.0, "settling_time_2pct_s": 30.0, "stick_count": 4},
           {"overshoot_pct": 9.0, "settling_time_2pct_s": math.nan, "stick_count": 5}]
    cand = [{"overshoot_pct": 10.0 + 2e-5, "settling_time_2pct_s": 30.003, "stick_count": 4},
            {"overshoot_pct": 9.0 - 5e-5, "settling_time_2pct_s": math.nan, "stick_count": 6}]
    s = peer.accuracy_summary(cand, ref)
    assert math.isclose(s["max_overshoot_err_pp"], 5e-5, rel_tol=1e-6)
    assert math.isclose(s["max_settling_err_s"], 0.003, rel_tol=1e-6)
    assert s["stick_mismatches"] == 1 and s["runs"] == 2


def test_unsupported_options():
    exact = SimpleNamespace(v_limit_V=math.inf, i_limit_A=math.inf, derivative_filter_N=math.inf,
                            plant_sensitivities=())
    assert peer.unsupported_options(exact) == []
    # an option an older SimOptions lacks (i_limit_A here) counts as absent
    limited = SimpleNamespace(v_limit_V=150.0, derivative_filter_N=200.0, plant_sensitivities=())
    assert peer.unsupported_options(limited) == ["v_limit_V=150", "derivative_filter_N=200"]


def test_state_scales_are_the_reference_models():
    """atol means the same as in engine/reference.py: relative to the same typical sizes."""
    from gimbal_mc.engine.params import SimOptions, load_preset
    from gimbal_mc.engine.reference import _Model

    p = load_preset()
    p = p.replace(K_s=p.K_s or -1.0)  # with the fed-back filter, whatever the preset's K_s
    ours = peer.state_scales(p.as_dict(), 1.0)
    theirs = _Model(p, SimOptions(step_rad=1.0))
    assert theirs.has_P
    assert list(ours) == list(theirs.scale()[:9])  # [I_M, beta, beta_dot, T_D, z, 4 filter states]


def test_format_table_aligns_columns():
    text = peer.format_table(["name", "value"], [["a", "1.5"], ["longer", "12.25"]])
    lines = text.splitlines()
    assert len({len(line) for line in lines}) == 1
    assert lines[2].startswith("a ") and lines[2].endswith("  1.5")
