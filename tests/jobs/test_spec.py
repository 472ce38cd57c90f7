"""The campaign spec: file formats, defaults, derived sizes and every refusal."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from gimbal_mc import engine
from gimbal_mc.jobs.spec import CampaignSpec, Requirement, SpecFileError, load_spec

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
FRICTION4 = ("K_V", "T_C", "T_DL", "T_S")

TOML_TEXT = """
name = "round-trip"
seed = 7
n_samples = 500
preset = "paper"
t_end_s = 120.0
sampler = "lhs"
gains = [0.0, 25.0, 50.0]
requirements = ["settling_time_2pct_s <= 40", "overshoot_pct < 15"]

[options]
dt_s = 0.05
q_weight = 2.0

[dispersions]
K_V = { kind = "uniform", pct = 25 }
T_C = { kind = "normal", sigma_pct = 10, truncate = true }
T_DL = { kind = "truncnormal", sigma_pct = 10, low_pct = 20, high_pct = 30 }
sigma = { kind = "lognormal", sigma_pct = 20 }
J_A = { kind = "fixed", value = 2000.0 }

[correlation]
params = ["K_V", "sigma"]
matrix = [[1.0, 0.5], [0.5, 1.0]]
"""

MAPPING = {
    "name": "round-trip", "seed": 7, "n_samples": 500, "preset": "paper", "t_end_s": 120.0, "sampler": "lhs",
    "gains": [0.0, 25.0, 50.0], "requirements": ["settling_time_2pct_s <= 40", "overshoot_pct < 15"],
    "options": {"dt_s": 0.05, "q_weight": 2.0},
    "dispersions": {
        "K_V": {"kind": "uniform", "pct": 25},
        "T_C": {"kind": "normal", "sigma_pct": 10, "truncate": True},
        "T_DL": {"kind": "truncnormal", "sigma_pct": 10, "low_pct": 20, "high_pct": 30},
        "sigma": {"kind": "lognormal", "sigma_pct": 20},
        "J_A": {"kind": "fixed", "value": 2000.0},
    },
    "correlation": {"params": ["K_V", "sigma"], "matrix": [[1.0, 0.5], [0.5, 1.0]]},
}


def base(**overrides):
    data = {"name": "t", "seed": 1, "n_samples": 100, "dispersions": {"K_V": {"kind": "uniform", "pct": 25}}}
    data.update(overrides)
    return data


def errors_of(data) -> list[dict]:
    with pytest.raises(ValidationError) as info:
        CampaignSpec.from_mapping(data)
    return info.value.errors()


def single_error(data) -> tuple[str, str]:
    errs = errors_of(data)
    assert len(errs) == 1, errs
    return ".".join(str(x) for x in errs[0]["loc"]), errs[0]["msg"]


# --------------------------------------------------------------------------- files


def test_toml_yaml_json_files_give_the_same_spec(tmp_path):
    (tmp_path / "c.toml").write_text(TOML_TEXT)
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(MAPPING))
    (tmp_path / "c.yml").write_text(yaml.safe_dump(MAPPING))
    (tmp_path / "c.json").write_text(json.dumps(MAPPING))
    specs = [load_spec(tmp_path / f) for f in ("c.toml", "c.yaml", "c.yml", "c.json")]
    assert all(s == specs[0] for s in specs[1:])
    s = specs[0]
    assert s.dispersions["T_C"].truncate is True
    assert s.requirements[1] == Requirement(metric="overshoot_pct", op="<", limit=15.0)
    assert s == CampaignSpec.from_mapping(MAPPING)


def test_dump_and_reload_round_trip(tmp_path):
    s = CampaignSpec.from_mapping(MAPPING)
    again = CampaignSpec.model_validate_json(s.model_dump_json())
    assert again == s
    dumped = s.model_dump(mode="json")
    assert dumped["requirements"] == ["settling_time_2pct_s <= 40.0", "overshoot_pct < 15.0"]
    (tmp_path / "d.yaml").write_text(yaml.safe_dump(dumped))
    assert load_spec(tmp_path / "d.yaml") == s
    (tmp_path / "d.json").write_text(json.dumps(dumped))
    assert load_spec(tmp_path / "d.json") == s


def test_requirements_also_accept_the_object_form():
    s = CampaignSpec.from_mapping(base(requirements=[{"metric": "overshoot_pct", "op": "<=", "limit": 15}]))
    assert str(s.requirements[0]) == "overshoot_pct <= 15.0"


def test_json_schema_is_available_for_the_rest_body():
    schema = CampaignSpec.model_json_schema()
    assert set(schema["properties"]) >= {"name", "seed", "n_samples", "dispersions", "gains", "requirements"}
    json.dumps(schema)


def test_file_errors(tmp_path):
    (tmp_path / "c.ini").write_text("x")
    with pytest.raises(SpecFileError, match="unknown spec format"):
        load_spec(tmp_path / "c.ini")
    (tmp_path / "c.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(SpecFileError, match="top level"):
        load_spec(tmp_path / "c.yaml")
    (tmp_path / "c.toml").write_text("name = \n")
    with pytest.raises(SpecFileError, match="cannot parse"):
        load_spec(tmp_path / "c.toml")
    with pytest.raises(SpecFileError, match="cannot read"):
        load_spec(tmp_path / "missing.json")


@pytest.mark.parametrize("name, size", [("paper-oat", 9), ("dispersion-25pct", 10_000), ("dispersion-50pct", 10_000)])
def test_examples_load(name, size):
    s = load_spec(EXAMPLES / f"{name}.toml")
    assert s.design_size() == size
    # W/O and the paper preset's effective gain, rounded to three digits in the files
    assert s.gains[0] == 0.0 and s.gains[1] == pytest.approx(engine.load_preset().K_s, rel=1e-3)
    if name != "paper-oat":
        pct = 25 if "25" in name else 50
        assert set(s.dispersions) == set(engine.FRICTION_NAMES)
        assert all(d.kind == "uniform" and d.pct == pct for d in s.dispersions.values())
    if name == "dispersion-25pct":
        assert [str(r) for r in s.requirements] == ["settling_time_2pct_s <= 70.0", "overshoot_pct <= 15.0"]


# --------------------------------------------------------------------------- defaults, sizes


def test_defaults_and_derived_values():
    s = CampaignSpec.from_mapping(base())
    assert s.gains == [0.0, engine.load_preset().K_s]  # W/O and the preset's own gain
    assert s.preset == "paper-fit" and s.t_end_s == 150.0 and s.sampler == "random"
    assert s.design == "sampled" and s.design_size() == 100 and s.max_size() == 100
    assert s.simulate_kwargs() == {"preset": "paper-fit", "t_end_s": 150.0}
    assert s.sim_options().t_end_s == 150.0
    s = CampaignSpec.from_mapping(base(options={"dt_s": 0.02, "v_limit_V": None}, t_end_s=60))
    assert s.simulate_kwargs() == {"preset": "paper-fit", "t_end_s": 60.0, "dt_s": 0.02}


def test_design_sizes():
    oat = CampaignSpec.from_mapping({"name": "o", "seed": 0,
                                     "dispersions": {p: {"kind": "one_at_a_time"} for p in FRICTION4}})
    assert oat.design == "one_at_a_time" and oat.design_size() == 9 and oat.n_samples is None
    levels = CampaignSpec.from_mapping({"name": "o", "seed": 0, "dispersions": {
        "K_V": {"kind": "one_at_a_time", "levels": [-30, -10, 10, 30]}, "T_C": {"kind": "one_at_a_time"}}})
    assert levels.design_size() == 1 + 4 + 2
    grid = CampaignSpec.from_mapping({"name": "g", "seed": 0, "dispersions": {
        "K_V": {"kind": "grid", "pct_values": [-20, 0, 20]}, "T_C": {"kind": "grid", "pct_values": [-10, 10]},
        "J_A": {"kind": "fixed", "value": 2000}}})
    assert grid.design_size() == 6
    nominal = CampaignSpec.from_mapping({"name": "n", "seed": 0, "dispersions": {"J_A": {"kind": "fixed"}}})
    assert nominal.design == "nominal" and nominal.design_size() == 1
    sal = CampaignSpec.from_mapping(base(sampler="saltelli", n_samples=64, dispersions={
        p: {"kind": "uniform", "pct": 25} for p in engine.FRICTION_NAMES}))
    assert sal.design_size() == 64 * (5 + 2)
    assert sal.saltelli_problem()["names"] == list(engine.FRICTION_NAMES)
    adaptive = CampaignSpec.from_mapping(base(adaptive={"target_halfwidth_s": 0.2, "max_samples": 1000}))
    assert adaptive.design_size() == 100 and adaptive.max_size() == 1000
    assert adaptive.adaptive.metric == "settling_time_2pct_s" and adaptive.adaptive.confidence == 0.95


def test_requirement_check_semantics():
    r = Requirement.model_validate("settling_time_2pct_s <= 40")
    assert r.check([39.0, 40.0, 41.0, np.nan]).tolist() == [True, True, False, False]
    assert Requirement.model_validate("overshoot_pct>2.5").check([2.5, 3]).tolist() == [False, True]


# --------------------------------------------------------------------------- refusals


def test_unknown_parameter_is_named_with_the_allowed_symbols():
    loc, msg = single_error(base(dispersions={"K_Q": {"kind": "uniform", "pct": 10}}))
    assert loc == "dispersions.K_Q"
    assert "unknown parameter 'K_Q'" in msg and "K_V, T_C, T_DL, T_S, sigma" in msg


def test_gain_parameter_cannot_be_dispersed():
    loc, msg = single_error(base(dispersions={"K_s": {"kind": "uniform", "pct": 10}}))
    assert loc == "dispersions.K_s" and "gains" in msg


def test_non_physical_uniform_is_refused_unless_truncated():
    loc, msg = single_error(base(dispersions={"T_C": {"kind": "uniform", "pct": 150}}))
    assert loc == "dispersions.T_C"
    assert "-3" in msg and "physical range" in msg and ">= 0" in msg and "truncate" in msg
    s = CampaignSpec.from_mapping(base(dispersions={"T_C": {"kind": "uniform", "pct": 150, "truncate": True}}))
    assert s.dispersions["T_C"].truncate
    # any pct is accepted while it stays physical; a strict bound refuses reaching it
    CampaignSpec.from_mapping(base(dispersions={"T_C": {"kind": "uniform", "pct": 100}}))
    loc, msg = single_error(base(dispersions={"T_DL": {"kind": "uniform", "pct": 100}}))
    assert loc == "dispersions.T_DL" and "> 0" in msg
    loc, _ = single_error(base(dispersions={"n_D": {"kind": "uniform", "pct": 60}}))
    assert loc == "dispersions.n_D"


def test_normal_needs_truncation_lognormal_only_for_bounds_above_zero():
    loc, msg = single_error(base(dispersions={"K_V": {"kind": "normal", "sigma_pct": 5}}))
    assert loc == "dispersions.K_V" and "truncate" in msg
    CampaignSpec.from_mapping(base(dispersions={"K_V": {"kind": "normal", "sigma_pct": 5, "truncate": True}}))
    CampaignSpec.from_mapping(base(dispersions={"K_V": {"kind": "lognormal", "sigma_pct": 50}}))
    loc, _ = single_error(base(dispersions={"n_D": {"kind": "lognormal", "sigma_pct": 10}}))
    assert loc == "dispersions.n_D"
    CampaignSpec.from_mapping(base(dispersions={"n_D": {"kind": "lognormal", "sigma_pct": 10, "truncate": True}}))
    loc, msg = single_error(base(dispersions={"T_C": {"kind": "truncnormal", "sigma_pct": 50, "low_pct": 120,
                                                      "high_pct": 50}}))
    assert loc == "dispersions.T_C" and "low_pct" in msg


def test_non_physical_design_level_and_fixed_value():
    loc, msg = single_error({"name": "o", "seed": 0, "dispersions": {
        "K_V": {"kind": "one_at_a_time", "levels": [20, -120]}}})
    assert loc == "dispersions.K_V" and "-120%" in msg
    loc, _ = single_error({"name": "g", "seed": 0, "dispersions": {"T_S": {"kind": "grid", "pct_values": [0, -101]}}})
    assert loc == "dispersions.T_S"
    loc, msg = single_error(base(dispersions={"J_A": {"kind": "fixed", "value": 0.0}}))
    assert loc == "dispersions.J_A.value" and "> 0" in msg


@pytest.mark.parametrize("text, fragment", [
    ("settling <= x", "unknown metric 'settling'"),
    ("settling_time_2pct_s == 40", "unsupported operator '=='"),
    ("settling_time_2pct_s => 40", "unsupported operator '=>'"),
    ("overshoot_pct <= fifteen", "not a finite number"),
    ("overshoot_pct <= inf", "not a finite number"),
    ("overshoot_pct", "is not of the form"),
    ("<= 40", "is not of the form"),
])
def test_bad_requirement(text, fragment):
    loc, msg = single_error(base(requirements=["overshoot_pct <= 15", text]))
    assert loc == "requirements.1" and fragment in msg
    if "metric" in fragment:
        assert "settling_time_2pct_s" in msg  # lists the allowed metrics


def test_gains_must_include_the_w_o_reference():
    loc, msg = single_error(base(gains=[25.0, 50.0]))
    assert loc == "gains" and "must include 0" in msg and "W/O" in msg
    assert single_error(base(gains=[0.0, 50.0, 50.0]))[0] == "gains"
    assert single_error(base(gains=[0.0, float("nan")]))[0].startswith("gains")
    assert CampaignSpec.from_mapping(base(gains=[-0.0, 10])).gains == [0.0, 10.0]


@pytest.mark.parametrize("matrix, fragment", [
    ([[1.0, 0.5], [0.4, 1.0]], "symmetric"),
    ([[1.0, 0.5], [0.5, 0.9]], "diagonal"),
    ([[1.0, 1.0], [1.0, 1.0]], "(-1, 1)"),
    ([[1.0, 0.5]], "2 x 2"),
])
def test_bad_correlation_matrix_2x2(matrix, fragment):
    data = base(dispersions={"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25}},
                correlation={"params": ["K_V", "T_C"], "matrix": matrix})
    loc, msg = single_error(data)
    assert loc.startswith("correlation") and fragment in msg


def test_correlation_not_positive_definite_or_on_undispersed_params():
    three = {p: {"kind": "uniform", "pct": 25} for p in ("K_V", "T_C", "T_S")}
    m = [[1.0, 0.9, -0.9], [0.9, 1.0, 0.9], [-0.9, 0.9, 1.0]]
    loc, msg = single_error(base(dispersions=three, correlation={"params": ["K_V", "T_C", "T_S"], "matrix": m}))
    assert loc == "correlation" and "positive definite" in msg
    loc, msg = single_error(base(correlation={"params": ["K_V", "T_C"], "matrix": [[1, 0.3], [0.3, 1]]}))
    assert loc == "correlation.params" and "'T_C'" in msg


def test_options_are_validated_by_the_engine():
    loc, msg = single_error(base(options={"dt_s": -1}))
    assert loc == "options.dt_s" and "> 0" in msg
    loc, msg = single_error(base(options={"no_such_option": 1}))
    assert loc == "options.no_such_option" and "dt_s" in msg
    loc, _ = single_error(base(options={"derivative": "both"}))
    assert loc == "options.derivative"
    loc, _ = single_error(base(options={"t_end_s": 10}))
    assert loc == "options.t_end_s"
    loc, _ = single_error(base(t_end_s=1.0, options={"dt_s": 2.0}))
    assert loc == "options.dt_s"
    loc, msg = single_error(base(options={"stuck_leaps": 1}))
    assert loc == "options.stuck_leaps" and "true or false" in msg


@pytest.mark.parametrize("overrides, loc", [
    ({"extra_field": 1}, "extra_field"),
    ({"seed": -1}, "seed"),
    ({"n_samples": 0}, "n_samples"),
    ({"n_samples": 10**8}, "n_samples"),
    ({"preset": "other"}, "preset"),
    ({"sampler": "halton"}, "sampler"),
    ({"t_end_s": 0}, "t_end_s"),
    ({"n_samples": None}, "n_samples"),
    ({"dispersions": {"K_V": {"kind": "uniform", "pct": 25, "sigma_pct": 3}}}, "dispersions.K_V.uniform.sigma_pct"),
    ({"dispersions": {"K_V": {"kind": "triangular", "pct": 25}}}, "dispersions.K_V"),
    ({"dispersions": {"K_V": {"kind": "uniform", "pct": -5}}}, "dispersions.K_V.uniform.pct"),
    ({"dispersions": {"K_V": {"kind": "uniform", "pct": 10}, "T_C": {"kind": "one_at_a_time"}}}, "dispersions"),
    ({"sampler": "saltelli", "dispersions": {"K_V": {"kind": "lognormal", "sigma_pct": 10}}}, "sampler"),
    ({"adaptive": {"target_halfwidth_s": 0.1, "max_samples": 50}}, "adaptive.max_samples"),
    ({"adaptive": {"target_halfwidth_s": 0.0, "max_samples": 500}}, "adaptive.target_halfwidth_s"),
    ({"adaptive": {"target_halfwidth_s": 0.1, "max_samples": 500, "metric": "nope"}}, "adaptive.metric"),
    ({"sampler": "lhs", "adaptive": {"target_halfwidth_s": 0.1, "max_samples": 500}}, "adaptive"),
])
def test_other_refusals(overrides, loc):
    assert single_error(base(**overrides))[0] == loc


def test_design_refusals():
    oat = {p: {"kind": "one_at_a_time"} for p in FRICTION4}
    loc, msg = single_error({"name": "o", "seed": 0, "n_samples": 100, "dispersions": oat})
    assert loc == "n_samples" and "9 case" in msg
    assert single_error({"name": "o", "seed": 0, "sampler": "sobol", "dispersions": oat})[0] == "sampler"
    loc, _ = single_error({"name": "o", "seed": 0, "dispersions": {
        "K_V": {"kind": "one_at_a_time"}, "T_C": {"kind": "grid", "pct_values": [1, 2]}}})
    assert loc == "dispersions"


def test_several_errors_are_reported_together():
    errs = errors_of(base(dispersions={"K_Q": {"kind": "uniform", "pct": 10},
                                       "T_C": {"kind": "uniform", "pct": 150}}, options={"dt_s": 0}))
    assert {".".join(map(str, e["loc"])) for e in errs} == {"dispersions.K_Q", "dispersions.T_C", "options.dt_s"}


def test_requirement_parsing_is_linear_and_capped():
    import time

    from gimbal_mc.jobs.spec import MAX_REQUIREMENT_CHARS, parse_requirement

    assert parse_requirement("  overshoot_pct>=3  ") == {"metric": "overshoot_pct", "op": ">=", "limit": 3.0}
    # the old pattern backtracked over the spaces: 42 s for 120 KB; now refused unparsed
    hostile = "overshoot_pct <=" + " " * 120_000 + "1x"
    t0 = time.perf_counter()
    with pytest.raises(ValidationError, match="at most 200"):
        CampaignSpec.from_mapping({"name": "r", "seed": 1, "requirements": [hostile]})
    assert time.perf_counter() - t0 < 0.5
    # at the cap, the worst case parses in linear time
    worst = "overshoot_pct <=" + " " * (MAX_REQUIREMENT_CHARS - 18) + "1x"
    t0 = time.perf_counter()
    for _ in range(1000):
        with pytest.raises(Exception):
            parse_requirement(worst)
    assert time.perf_counter() - t0 < 2.0


def test_a_non_utf8_spec_file_is_a_spec_file_error(tmp_path):
    from gimbal_mc.jobs.spec import SpecFileError, load_spec

    path = tmp_path / "latin1.toml"
    path.write_bytes('name = "Düsseldorf"\nseed = 1\n'.encode("latin-1"))
    with pytest.raises(SpecFileError, match="not UTF-8"):
        load_spec(path)


def test_a_spec_on_the_physical_preset_runs_its_options_and_an_unknown_preset_lists_the_shipped_ones():
    from gimbal_mc.engine.params import preset_options

    s = CampaignSpec.from_mapping(base(preset="ssf"))
    o = preset_options("ssf")
    opts = s.sim_options()
    assert (opts.i_limit_A, opts.v_limit_V, opts.derivative_filter_N) == (o["i_limit_A"], o["v_limit_V"],
                                                                         o["derivative_filter_N"])
    assert s.gains == [0.0, engine.load_preset("ssf").K_s]
    mine = CampaignSpec.from_mapping(base(preset="ssf", options={"i_limit_A": 2.0}))
    assert mine.sim_options().i_limit_A == 2.0  # the spec's own option wins
    assert CampaignSpec.from_mapping(base(preset="paper")).nominal() == engine.load_preset("paper-fit").as_dict()
    with pytest.raises(ValueError, match="paper-fit, ssf, paper"):
        CampaignSpec.from_mapping(base(preset="nope"))
