"""Campaign execution: chunk-, thread- and resume-invariant Parquet, clear errors."""

import json

import numba
import pyarrow.parquet as pq
import pytest

from jobs.run import CampaignError, run_campaign
from jobs.spec import CampaignSpec
from service.cli import main

SPEC = {
    "name": "small", "seed": 11, "n_samples": 30, "t_end_s": 40.0, "gains": [0.0, 50.0],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25},
                    "T_S": {"kind": "uniform", "pct": 25}},
    "requirements": ["settling_time_5pct_s <= 40", "overshoot_pct <= 12"],
}
FILES = ("runs.parquet", "summary.parquet", "sensitivity.parquet")


def spec(**changes):
    return CampaignSpec.from_mapping({**SPEC, **changes})


def contents(out):
    return {name: (out / name).read_bytes() for name in FILES}


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("one_chunk")
    run_campaign(spec(), out, chunk=30)
    return out, contents(out)


def test_results_are_complete_and_carry_provenance(reference_run):
    out, _ = reference_run
    runs = pq.read_table(out / "runs.parquet")
    assert runs.num_rows == 60
    df = runs.to_pandas()
    assert sorted(df.groupby("sample").size().unique()) == [2]
    assert {"sample", "gain", "K_V", "T_C", "T_S", "overshoot_pct", "settling_time_2pct_s", "status"} <= set(df)
    meta = runs.schema.metadata
    assert json.loads(meta[b"gimbal_mc.spec"])["name"] == "small"
    assert meta[b"gimbal_mc.preset"] == b"paper" and meta[b"gimbal_mc.version"]
    assert json.loads((out / "spec.json").read_text())["seed"] == 11


def test_bitwise_identical_across_chunk_sizes_and_threads(reference_run, tmp_path):
    _, expected = reference_run
    run_campaign(spec(), tmp_path / "chunk7", chunk=7)
    assert contents(tmp_path / "chunk7") == expected
    previous = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        run_campaign(spec(), tmp_path / "one_thread", chunk=4)
    finally:
        numba.set_num_threads(previous)
    assert contents(tmp_path / "one_thread") == expected


def test_interrupted_then_resumed_run_is_identical_and_loses_nothing(reference_run, tmp_path):
    _, expected = reference_run
    out = tmp_path / "interrupted"
    partial = run_campaign(spec(), out, chunk=8, stop_after_chunks=2)
    assert partial.n_rows == 0 and not (out / "runs.parquet").exists()
    assert len(list((out / "parts").glob("*.parquet"))) == 2
    resumed = run_campaign(spec(), out, chunk=8, resume=True)
    assert resumed.chunks_run == 2  # only the missing chunks
    assert contents(out) == expected


def test_directory_guards(reference_run, tmp_path):
    out, _ = reference_run
    with pytest.raises(CampaignError, match="--resume"):
        run_campaign(spec(), out, chunk=30)
    with pytest.raises(CampaignError, match="different campaign"):
        run_campaign(spec(seed=12), out, chunk=30, resume=True)


@pytest.mark.parametrize("dispersions, field", [
    ({"K_X": {"kind": "uniform", "pct": 10}}, "K_X"),
    ({"T_C": {"kind": "uniform", "pct": 150}}, "T_C"),
    ({"J_A": {"kind": "normal", "sigma_pct": 10}}, "J_A"),
])
def test_cli_refuses_bad_specs_with_exit_2(tmp_path, capsys, dispersions, field):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**SPEC, "dispersions": dispersions}))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err


def test_cli_refuses_a_bad_requirement(tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**SPEC, "requirements": ["settling <= 40"]}))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "requirements" in capsys.readouterr().err


def test_cli_run_and_summarize(tmp_path, capsys):
    path = tmp_path / "small.json"
    path.write_text(json.dumps(SPEC))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--chunk", "16", "--quiet"]) == 0
    assert main(["summarize", str(tmp_path / "out"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert {r["gain"] for r in report["paired"]} == {50.0}
    assert main(["summarize", str(tmp_path / "missing")]) == 2


def adaptive_spec(target):
    return spec(n_samples=8, adaptive={"target_halfwidth_s": target, "max_samples": 24,
                                       "metric": "settling_time_5pct_s"})


def test_adaptive_stopping_stops_at_a_checkpoint_whatever_the_chunk(tmp_path):
    loose = run_campaign(adaptive_spec(1e6), tmp_path / "loose", chunk=5)
    assert loose.n_samples == 8 and loose.n_rows == 16
    tight = run_campaign(adaptive_spec(1e-12), tmp_path / "tight", chunk=5)
    assert tight.n_samples == 24 and tight.n_rows == 48  # never narrow enough: the cap
    other = run_campaign(adaptive_spec(1e-12), tmp_path / "tight3", chunk=3)
    assert contents(tmp_path / "tight3") == contents(tmp_path / "tight")
    # samples are the same as a fixed-size run's first samples
    fixed = run_campaign(spec(n_samples=24), tmp_path / "fixed", chunk=24)
    assert pq.read_table(tmp_path / "fixed" / "runs.parquet").to_pandas().equals(
        pq.read_table(tmp_path / "tight" / "runs.parquet").to_pandas())
    assert other.n_samples == fixed.n_samples == 24


def test_saltelli_campaign_writes_sobol_indices(tmp_path):
    s = spec(n_samples=8, sampler="saltelli")
    run_campaign(s, tmp_path / "sobol", chunk=13)
    sens = pq.read_table(tmp_path / "sobol" / "sensitivity.parquet").to_pandas()
    sobol = sens[sens.method == "sobol"]
    assert set(sobol.parameter) == {"K_V", "T_C", "T_S"}
    assert {"S1", "ST", "S1_conf", "ST_conf"} <= set(sobol.columns)
    # the overshoot hardly depends on static friction once it breaks away
    row = sobol[(sobol.gain == 0.0) & (sobol.metric == "overshoot_pct")].set_index("parameter")
    assert row.loc["T_S", "ST"] < row.loc["K_V", "ST"] + row.loc["T_C", "ST"]
    assert (sens[sens.method == "spearman"].shape[0]) > 0
