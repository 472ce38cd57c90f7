"""Parameter and option validation: every bad input names its field and the allowed range."""

import math

import numpy as np
import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.params import PARAMETER_NAMES, ParameterError, Parameters, load_preset, make_options, parameter_table


def test_paper_preset_has_the_papers_values():
    p = load_preset("paper")
    assert (p.K_V, p.T_C, p.T_DL, p.T_S, p.sigma) == (81.4, 6.0, 24.0, 12.0, 900.0)
    assert (p.Kp, p.Ki, p.Kd) == (7430.0, 250.0, 17530.0)
    # K_s is the effective gain: the paper's 50 times a fitted scale (docs/CALIBRATION.md)
    prov = engine.preset_document("paper")["provenance"]
    assert prov["paper_gain"] == 50.0 and abs(p.K_s) == pytest.approx(prov["K_s_scale"] * 50.0, rel=1e-12)
    assert p.n_D == 2.0


@pytest.mark.parametrize("field, value, allowed", [
    ("J_A", -1.0, "> 0"), ("L_M", 0.0, "> 0"), ("R_M", -5.0, "> 0"), ("T_DL", 0.0, "> 0"),
    ("sigma", 0.0, "> 0"), ("T_C", -0.1, ">= 0"), ("K_V", math.nan, ">= 0"), ("T_S", math.inf, ">= 0"),
])
def test_out_of_range_parameter_names_field_and_range(field, value, allowed):
    with pytest.raises(ParameterError) as err:
        load_preset().replace(**{field: value})
    assert err.value.field == field
    assert field in str(err.value) and allowed in str(err.value)


def test_unknown_parameter_is_refused():
    with pytest.raises(ParameterError) as err:
        load_preset().replace(K_X=1.0)
    assert err.value.field == "K_X"
    with pytest.raises(ParameterError, match="K_Q"):
        engine.simulate({"K_Q": [1.0]})


def test_table_error_names_column_and_row():
    samples = pd.DataFrame({"J_A": [100.0, 200.0, -3.0], "T_C": [1.0, 2.0, 3.0]})
    with pytest.raises(ParameterError) as err:
        parameter_table(samples, load_preset())
    assert err.value.field == "J_A" and "row 2" in str(err.value)
    with pytest.raises(ParameterError, match="T_C"):
        engine.simulate({"T_C": [1.0, np.nan]})
    with pytest.raises(ParameterError, match="T_C"):
        engine.simulate({"T_C": ["a", "b"]})


def test_missing_columns_take_the_preset_and_order_is_kept():
    base = load_preset()
    table = parameter_table({"T_C": [1.0, 2.0]}, base)
    assert table.shape == (2, len(PARAMETER_NAMES))
    assert list(table[:, PARAMETER_NAMES.index("T_C")]) == [1.0, 2.0]
    assert np.all(table[:, PARAMETER_NAMES.index("J_A")] == base.J_A)


@pytest.mark.parametrize("option, value", [
    ("t_end_s", -1.0), ("dt_s", 0.0), ("derivative", "both"), ("feedback_param", "J_A"),
    ("feedback_state", "z"), ("v_limit_V", -3.0), ("max_events", 0), ("q_weight", -1.0), ("bogus", 1),
    ("stick_band_rad_s", -1e-3), ("stick_band_rad_s", float("nan")),
])
def test_bad_options_name_the_field(option, value):
    with pytest.raises(ParameterError) as err:
        make_options(**{option: value})
    assert err.value.field == option


def test_parameters_from_mapping_requires_all_without_base():
    with pytest.raises(ParameterError, match="missing"):
        Parameters.from_mapping({"K_V": 1.0})


# ------------------------------------------------------------------ motor energy consistency

def test_consistent_K_BEMF_is_K_T_converted_to_SI():
    """K_T in N·m/A equals K_BEMF in V·s/rad for a lossless motor: check the constant
    against the inch-pound definition (1 lbf = 4.4482216152605 N, 1 in = 0.0254 m)."""
    from gimbal_mc.engine.params import consistent_K_BEMF

    n_m_per_in_lbf = 4.4482216152605 * 0.0254
    assert consistent_K_BEMF(9.024) == pytest.approx(9.024 * n_m_per_in_lbf, rel=1e-5)


def _preset_doc(**parameters):
    doc = engine.preset_document("paper")
    values = {k: v for k, v in doc["parameters"].items() if k not in ("K_BEMF", "K_BEMF_free")}
    return {**doc, "parameters": {**values, **parameters}}


def test_a_preset_derives_K_BEMF_from_K_T_unless_it_frees_it():
    from gimbal_mc.engine.params import consistent_K_BEMF, energy_consistency, preset_parameters

    derived = preset_parameters(_preset_doc())
    assert derived.K_BEMF == consistent_K_BEMF(derived.K_T) and derived.energy_consistent
    assert energy_consistency(derived)["note"] == "" and derived.K_BEMF_ratio == pytest.approx(1.0)
    # a stated consistent value is accepted; an inconsistent one only when freed
    assert preset_parameters(_preset_doc(K_BEMF=consistent_K_BEMF(derived.K_T))).energy_consistent
    with pytest.raises(ParameterError) as err:
        preset_parameters(_preset_doc(K_BEMF=5.0))
    assert err.value.field == "K_BEMF" and "K_BEMF_free" in err.value.allowed
    freed = preset_parameters(_preset_doc(K_BEMF=5.0, K_BEMF_free=True))
    assert freed.K_BEMF == 5.0 and not freed.energy_consistent
    info = energy_consistency(freed)
    assert info["K_BEMF_ratio"] == pytest.approx(5.0 / consistent_K_BEMF(freed.K_T), rel=1e-15)
    assert "not energy-consistent" in info["note"]
    with pytest.raises(ParameterError):
        preset_parameters(_preset_doc(K_BEMF_free=True))  # freed, but no value to keep


def test_the_paper_preset_frees_its_inconsistent_K_BEMF_and_says_so():
    doc = engine.preset_document("paper")
    assert doc["parameters"]["K_BEMF_free"] is True
    p = load_preset("paper")
    assert not p.energy_consistent
    assert p.K_BEMF_ratio == pytest.approx(p.K_BEMF / (0.112985 * p.K_T), rel=1e-15)


def test_a_consistent_motor_stays_consistent_when_K_T_changes():
    from gimbal_mc.engine.params import consistent_K_BEMF

    p = load_preset().replace(K_BEMF=consistent_K_BEMF(load_preset().K_T))
    assert p.replace(K_T=10.0).K_BEMF == consistent_K_BEMF(10.0)
    assert Parameters.from_mapping({"K_T": 11.0}, p).K_BEMF == consistent_K_BEMF(11.0)
    table = parameter_table({"K_T": [9.0, 10.0]}, p)
    np.testing.assert_array_equal(table[:, PARAMETER_NAMES.index("K_BEMF")], consistent_K_BEMF(np.array([9.0, 10.0])))
    # a stated K_BEMF wins, and a freed motor keeps its own K_BEMF when K_T moves
    assert p.replace(K_T=10.0, K_BEMF=3.0).K_BEMF == 3.0
    paper = load_preset()
    assert paper.replace(K_T=10.0).K_BEMF == paper.K_BEMF
    assert (parameter_table({"K_T": [9.0, 10.0]}, paper)[:, PARAMETER_NAMES.index("K_BEMF")] == paper.K_BEMF).all()
