"""`gimbal-mc simulate --preset ssf --json --dispersed N`: the physical preset's motor is
energy-consistent and its drive stays within the bus and the current limit, on the
nominal run and on N dispersed samples, on the fast engine and on the reference model
(issue 11, "Done when")."""

from __future__ import annotations

import json

import pytest

from gimbal_mc.engine.params import K_BEMF_PER_K_T, preset_options
from gimbal_mc.service.cli import main


def _run(capsys, *args) -> dict:
    assert main(["simulate", "--preset", "ssf", "--json", *args]) == 0
    return json.loads(capsys.readouterr().out)


def _check(doc: dict, n: int, tol: float = 1e-9) -> None:
    """``tol``: the relative excess allowed (the fast engine: round-off; the reference: its
    integration tolerance, rtol 1e-10 nominal and 1e-8 on the samples)."""
    o = preset_options("ssf")
    assert doc["motor"]["energy_consistent"]
    assert doc["parameters"]["K_BEMF"] == pytest.approx(K_BEMF_PER_K_T * doc["parameters"]["K_T"], rel=1e-15)
    lim = doc["limits"]
    assert lim["v_limit_V"] == o["v_limit_V"] and lim["i_limit_A"] == o["i_limit_A"]
    assert lim["within"] is True
    assert lim["dispersed"]["samples"] == n and lim["dispersed"]["level_pct"] == 25.0
    assert doc["peak_voltage_V"] <= o["v_limit_V"] * (1 + tol)
    assert doc["peak_current_A"] <= o["i_limit_A"] * (1 + tol)
    assert lim["dispersed"]["max_peak_voltage_V"] <= o["v_limit_V"] * (1 + tol)
    assert lim["dispersed"]["max_peak_current_A"] <= o["i_limit_A"] * (1 + tol)
    # the limits bind: the check is not vacuous
    assert lim["dispersed"]["max_peak_current_A"] >= 0.99 * o["i_limit_A"]


def test_fast_engine_stays_within_the_limits_on_1000_dispersed_samples(capsys):
    _check(_run(capsys, "--dispersed", "1000"), 1000)


@pytest.mark.slow
def test_reference_model_stays_within_the_limits(capsys):
    _check(_run(capsys, "--reference", "--dispersed", "2", "--t-end", "30"), 2, tol=1e-6)


def test_a_bad_dispersion_level_is_a_usage_error(capsys):
    assert main(["simulate", "--preset", "ssf", "--dispersed", "10", "--level", "150"]) == 2
    assert "level" in capsys.readouterr().err
