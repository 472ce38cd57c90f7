"""Drawing the sample table: marginals (goodness of fit), copula, designs, determinism."""

import time

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from gimbal_mc import engine
from gimbal_mc.engine.params import parameter_table
from gimbal_mc.jobs.sampling import chunks, draw
from gimbal_mc.jobs.spec import CampaignSpec

NOM = engine.load_preset("paper").as_dict()
FRICTION4 = ("K_V", "T_C", "T_DL", "T_S")


def spec(dispersions, n=5000, seed=12345, **kw) -> CampaignSpec:
    return CampaignSpec.from_mapping({"name": "t", "seed": seed, "n_samples": n, "dispersions": dispersions, **kw})


def truncnorm(mu, sd, lo, hi):
    return stats.truncnorm((lo - mu) / sd, (hi - mu) / sd, loc=mu, scale=sd)


# (parameter, dispersion, the intended marginal as a frozen scipy distribution)
MARGINALS = [
    ("K_V", {"kind": "uniform", "pct": 25}, stats.uniform(NOM["K_V"] * 0.75, NOM["K_V"] * 0.5)),
    ("T_C", {"kind": "uniform", "pct": 150, "truncate": True}, stats.uniform(0.0, NOM["T_C"] * 2.5)),
    ("T_S", {"kind": "normal", "sigma_pct": 10, "truncate": True},
     truncnorm(NOM["T_S"], NOM["T_S"] * 0.1, 0.0, np.inf)),
    ("T_C", {"kind": "normal", "sigma_pct": 80, "truncate": True},
     truncnorm(NOM["T_C"], NOM["T_C"] * 0.8, 0.0, np.inf)),
    ("T_DL", {"kind": "truncnormal", "sigma_pct": 10, "low_pct": 15, "high_pct": 25},
     truncnorm(NOM["T_DL"], NOM["T_DL"] * 0.1, NOM["T_DL"] * 0.85, NOM["T_DL"] * 1.25)),
    ("T_DL", {"kind": "truncnormal", "sigma_pct": 60, "low_pct": 200, "high_pct": 50, "truncate": True},
     truncnorm(NOM["T_DL"], NOM["T_DL"] * 0.6, 0.0, NOM["T_DL"] * 1.5)),
    ("sigma", {"kind": "lognormal", "sigma_pct": 30}, stats.lognorm(s=0.3, scale=NOM["sigma"])),
    ("n_D", {"kind": "lognormal", "sigma_pct": 40, "truncate": True}, None),  # lognormal conditioned on >= 1
]


def _ks_cdf(dist):
    if dist is not None:
        return dist.cdf
    # n_D: lognormal(s=0.4, median 2) conditioned on >= 1
    base = stats.lognorm(s=0.4, scale=NOM["n_D"])
    f1 = base.cdf(1.0)
    return lambda x: (base.cdf(x) - f1) / (1.0 - f1)


@pytest.mark.parametrize("sampler", ["random", "lhs", "sobol"])
@pytest.mark.parametrize("param, dispersion, dist", MARGINALS,
                         ids=[f"{p}-{d['kind']}{'-trunc' if d.get('truncate') else ''}-{i}"
                              for i, (p, d, _) in enumerate(MARGINALS)])
def test_marginal_goodness_of_fit(sampler, param, dispersion, dist):
    s = spec({param: dispersion, "K_V" if param != "K_V" else "T_C": {"kind": "uniform", "pct": 10}},
             sampler=sampler)
    x = draw(s)[param].to_numpy()
    assert x.shape == (5000,)
    ps = engine.params.SPEC_BY_NAME[param]
    assert np.all(x > ps.lower) if ps.strict else np.all(x >= ps.lower)
    p = stats.kstest(x, _ks_cdf(dist)).pvalue
    assert p > 0.01, p


def test_documented_parameterisations():
    """lognormal: median nominal, log-sd sigma_pct/100; normal: sd sigma_pct % of nominal."""
    x = draw(spec({"sigma": {"kind": "lognormal", "sigma_pct": 30}}, n=20000))["sigma"].to_numpy()
    assert abs(np.std(np.log(x)) - 0.30) < 0.004  # a CV of 30 % would give 0.2935
    assert abs(np.median(x) / NOM["sigma"] - 1) < 0.01
    y = draw(spec({"K_V": {"kind": "normal", "sigma_pct": 10, "truncate": True}}, n=20000))["K_V"].to_numpy()
    assert abs(np.std(y) / (0.1 * NOM["K_V"]) - 1) < 0.02 and abs(np.mean(y) / NOM["K_V"] - 1) < 0.002


def test_random_stream_layout():
    """Sample i, parameter j (PARAMETER_NAMES index) is word 16 i + j of Philox4x64 keyed by the seed."""
    s = spec({"T_C": {"kind": "uniform", "pct": 25}, "sigma": {"kind": "uniform", "pct": 25}}, n=300, seed=99)
    words = np.random.Philox(key=99).random_raw(16 * 300).reshape(300, 16)
    for p in ("T_C", "sigma"):
        u = ((words[:, engine.PARAMETER_NAMES.index(p)] >> np.uint64(12)).astype(float) + 0.5) * 2.0**-52
        lo, hi = NOM[p] * 0.75, NOM[p] * 1.25
        np.testing.assert_allclose(draw(s)[p].to_numpy(), lo + u * (hi - lo), rtol=1e-15)


def test_random_sampler_is_not_lhs_like():
    """Plain Monte Carlo: the KS statistic behaves like an iid sample's, not a stratified one's."""
    pvals = [stats.kstest(draw(spec({"K_V": {"kind": "uniform", "pct": 25}}, seed=s))["K_V"],
                          MARGINALS[0][2].cdf).pvalue for s in range(40)]
    # iid: p-values are uniform; a stratified design would give p ~ 1 every time
    assert 0.3 < np.mean(pvals) < 0.7 and min(pvals) < 0.2


@pytest.mark.parametrize("sampler", ["random", "lhs", "sobol"])
def test_copula_reproduces_the_spearman_correlation(sampler):
    s = spec({"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "lognormal", "sigma_pct": 30},
              "T_S": {"kind": "truncnormal", "sigma_pct": 10, "low_pct": 20, "high_pct": 20}},
             n=20000, sampler=sampler,
             correlation={"params": ["T_C", "K_V", "T_S"],
                          "matrix": [[1.0, 0.6, -0.3], [0.6, 1.0, 0.0], [-0.3, 0.0, 1.0]]})
    df = draw(s)
    rho = stats.spearmanr(df[["T_C", "K_V", "T_S"]].to_numpy()).statistic
    assert abs(rho[0, 1] - 0.6) < 0.03
    assert abs(rho[0, 2] + 0.3) < 0.03
    assert abs(rho[1, 2]) < 0.03
    # the marginals survive the copula
    assert stats.kstest(df["K_V"], MARGINALS[0][2].cdf).pvalue > 0.01
    assert stats.kstest(df["T_C"], stats.lognorm(s=0.3, scale=NOM["T_C"]).cdf).pvalue > 0.01


def test_uncorrelated_params_stay_independent():
    df = draw(spec({p: {"kind": "uniform", "pct": 25} for p in engine.FRICTION_NAMES}, n=20000))
    rho = stats.spearmanr(df[list(engine.FRICTION_NAMES)].to_numpy()).statistic
    assert np.abs(rho - np.eye(5)).max() < 0.03


CHUNKED = {
    "K_V": {"kind": "uniform", "pct": 25},
    "T_C": {"kind": "lognormal", "sigma_pct": 30},
    "T_DL": {"kind": "truncnormal", "sigma_pct": 20, "low_pct": 30, "high_pct": 40},
    "T_S": {"kind": "normal", "sigma_pct": 60, "truncate": True},
    "sigma": {"kind": "uniform", "pct": 120, "truncate": True},
    "J_A": {"kind": "fixed", "value": 2100.0},
}
CORR = {"params": ["K_V", "T_C", "T_S"], "matrix": [[1.0, 0.5, 0.2], [0.5, 1.0, -0.4], [0.2, -0.4, 1.0]]}


def assert_chunk_invariant(s, sizes=(7, 1000, 3333)):
    full = draw(s)
    n = len(full)
    assert full["sample"].tolist() == list(range(n))
    singles = pd.concat([draw(s, i, i + 1) for i in range(min(n, 64))])  # chunks of one row
    pd.testing.assert_frame_equal(singles, full.iloc[:64], check_exact=True)
    for size in sizes:
        parts = pd.concat(list(chunks(s, size)))
        pd.testing.assert_frame_equal(parts, full, check_exact=True)
        assert np.array_equal(parts.drop(columns="case", errors="ignore").to_numpy().view(np.uint64),
                              full.drop(columns="case", errors="ignore").to_numpy().view(np.uint64))
    # arbitrary, uneven boundaries and out-of-order chunks
    cuts = sorted({0, n} | {c for c in (3, 4, 500, 501, 2049) if c < n})
    pieces = {(a, b): draw(s, a, b) for a, b in reversed(list(zip(cuts[:-1], cuts[1:])))}
    pd.testing.assert_frame_equal(pd.concat([pieces[k] for k in sorted(pieces)]), full, check_exact=True)


@pytest.mark.parametrize("sampler", ["random", "lhs", "sobol"])
@pytest.mark.parametrize("correlated", [False, True])
def test_chunk_invariance(sampler, correlated):
    s = spec(CHUNKED, n=4000, sampler=sampler, correlation=CORR if correlated else None)
    assert_chunk_invariant(s)


def test_chunk_invariance_saltelli_and_designs():
    sal = spec({p: {"kind": "uniform", "pct": 25} for p in FRICTION4}, n=128, sampler="saltelli")
    assert len(draw(sal)) == 128 * 6
    assert_chunk_invariant(sal, sizes=(5, 100))
    grid = CampaignSpec.from_mapping({"name": "g", "seed": 0, "dispersions": {
        "K_V": {"kind": "grid", "pct_values": [-20, 0, 20]}, "T_C": {"kind": "grid", "pct_values": [-10, 10]},
        "T_S": {"kind": "grid", "pct_values": [-5, 0, 5, 10]}}})
    assert_chunk_invariant(grid, sizes=(5, 7))


def test_determinism_and_seed():
    s = spec(CHUNKED, n=1000, correlation=CORR)
    pd.testing.assert_frame_equal(draw(s), draw(CampaignSpec.model_validate_json(s.model_dump_json())),
                                  check_exact=True)
    other = draw(spec(CHUNKED, n=1000, seed=12346, correlation=CORR))
    assert not np.any(other["K_V"].to_numpy() == draw(s)["K_V"].to_numpy())


def test_random_sample_i_depends_only_on_seed_and_i():
    """Without correlation, a parameter's draws do not depend on n_samples or on the other parameters."""
    small = draw(spec({"T_C": {"kind": "uniform", "pct": 25}}, n=100))
    big = draw(spec({"K_V": {"kind": "uniform", "pct": 10}, "T_C": {"kind": "uniform", "pct": 25},
                     "sigma": {"kind": "lognormal", "sigma_pct": 5}}, n=5000), 0, 100)
    assert np.array_equal(small["T_C"].to_numpy(), big["T_C"].to_numpy())


def test_sobol_prefix_does_not_depend_on_n_samples():
    a = draw(spec(CHUNKED, n=1000, sampler="sobol"))
    b = draw(spec(CHUNKED, n=4096, sampler="sobol"), 0, 1000)
    pd.testing.assert_frame_equal(a, b, check_exact=True)


@pytest.mark.parametrize("sampler", ["random", "sobol"])
def test_adaptive_draws_past_n_samples_up_to_the_cap(sampler):
    s = spec(CHUNKED, n=1000, sampler=sampler, adaptive={"target_halfwidth_s": 0.1, "max_samples": 3000})
    longer = spec(CHUNKED, n=3000, sampler=sampler)
    assert len(draw(s)) == 1000
    pd.testing.assert_frame_equal(draw(s, 1000, 3000), draw(longer, 1000, 3000), check_exact=True)
    with pytest.raises(ValueError, match="stop <= 3000"):
        draw(s, 0, 3001)


def test_draw_bounds_are_checked():
    s = spec(CHUNKED, n=100)
    for a, b in [(-1, 10), (10, 5), (0, 101)]:
        with pytest.raises(ValueError):
            draw(s, a, b)
    empty = draw(s, 50, 50)
    assert len(empty) == 0 and list(empty.columns) == list(draw(s, 0, 1).columns)


def test_columns_and_engine_compatibility():
    s = spec(CHUNKED, n=200, correlation=CORR)
    df = draw(s)
    assert list(df.columns) == ["sample", "K_V", "T_C", "T_DL", "T_S", "sigma", "J_A"]
    assert s.parameter_columns() == ["K_V", "T_C", "T_DL", "T_S", "sigma", "J_A"]
    assert (df["J_A"] == 2100.0).all()
    assert df["sample"].dtype == np.int64
    table = parameter_table(df[s.parameter_columns()], engine.load_preset("paper"))  # validates every row
    assert table.shape == (200, len(engine.PARAMETER_NAMES))


def test_paper_one_at_a_time_cases():
    s = CampaignSpec.from_mapping({"name": "paper", "seed": 0,
                                   "dispersions": {p: {"kind": "one_at_a_time", "pct": 20} for p in FRICTION4}})
    df = draw(s)
    assert len(df) == 9 and "case" in df.columns
    assert df["case"].tolist() == ["nominal", "K_V+20%", "K_V-20%", "T_C+20%", "T_C-20%", "T_DL+20%", "T_DL-20%",
                                   "T_S+20%", "T_S-20%"]
    nominal = np.array([NOM[p] for p in FRICTION4])
    values = df[list(FRICTION4)].to_numpy()
    assert np.array_equal(values[0], nominal)
    for k, p in enumerate(FRICTION4):
        for row, factor in ((1 + 2 * k, 1.2), (2 + 2 * k, 0.8)):
            expected = nominal.copy()
            expected[k] = NOM[p] * factor
            np.testing.assert_allclose(values[row], expected, rtol=1e-15)
    assert_chunk_invariant(s, sizes=(2, 4))


def test_grid_cases():
    s = CampaignSpec.from_mapping({"name": "g", "seed": 0, "dispersions": {
        "K_V": {"kind": "grid", "pct_values": [-20, 20]}, "T_C": {"kind": "grid", "pct_values": [-10, 0, 10]}}})
    df = draw(s)
    assert df["case"].tolist() == ["K_V-20%,T_C-10%", "K_V-20%,T_C+0%", "K_V-20%,T_C+10%",
                                   "K_V+20%,T_C-10%", "K_V+20%,T_C+0%", "K_V+20%,T_C+10%"]
    np.testing.assert_allclose(df["T_C"], NOM["T_C"] * np.array([0.9, 1.0, 1.1, 0.9, 1.0, 1.1]), rtol=1e-15)
    np.testing.assert_allclose(df["K_V"], NOM["K_V"] * np.repeat([0.8, 1.2], 3), rtol=1e-15)


def test_nominal_design_has_one_case():
    s = CampaignSpec.from_mapping({"name": "n", "seed": 0, "dispersions": {"J_A": {"kind": "fixed", "value": 2e3}}})
    df = draw(s)
    assert df.to_dict("list") == {"sample": [0], "case": ["nominal"], "J_A": [2000.0]}


def test_saltelli_matches_salib():
    from SALib.sample import sobol as salib_sobol

    s = spec({p: {"kind": "uniform", "pct": 25} for p in FRICTION4}, n=64, sampler="saltelli")
    problem = s.saltelli_problem()
    assert problem["bounds"][0] == [NOM["K_V"] * 0.75, NOM["K_V"] * 1.25]
    expected = salib_sobol.sample(problem, 64, calc_second_order=False, scramble=True, seed=12345)
    assert np.array_equal(draw(s)[list(FRICTION4)].to_numpy(), expected)


def test_one_million_random_samples_is_fast():
    s = spec({p: {"kind": "uniform", "pct": 25} for p in engine.FRICTION_NAMES}, n=1_000_000)
    t0 = time.perf_counter()
    df = draw(s)
    elapsed = time.perf_counter() - t0
    assert len(df) == 1_000_000
    assert elapsed < 20.0, elapsed  # a smoke check; measured about 0.4 s


@pytest.mark.parametrize("param, dispersion, dist", [m for m in MARGINALS if m[1]["kind"] != "uniform"],
                         ids=[f"{p}-{d['kind']}-{i}" for i, (p, d, _) in enumerate(MARGINALS) if d["kind"] != "uniform"])
def test_scipy_marginals_keep_the_closed_form_numbers(param, dispersion, dist):
    """The marginals are scipy.stats ppf calls; the draws equal the closed-form inverse CDFs
    they replaced, F^-1(F(a) + u (F(b) - F(a))) with ndtr/ndtri, to 1e-12 relative."""
    from scipy import special

    from gimbal_mc.jobs.sampling import _random_uniforms

    s = spec({param: dispersion}, n=20000, seed=7)
    got = draw(s)[param].to_numpy()
    u = _random_uniforms(7, [engine.PARAMETER_NAMES.index(param)], 0, 20000)[:, 0]
    nom, bound = NOM[param], engine.params.SPEC_BY_NAME[param].lower
    d = dispersion
    if d["kind"] == "lognormal":
        sd = d["sigma_pct"] / 100
        if d.get("truncate") and bound > 0:
            pa = special.ndtr((np.log(bound) - np.log(nom)) / sd)
            u = pa + u * (1.0 - pa)
        want = nom * np.exp(sd * special.ndtri(u))
    else:
        sd = nom * d["sigma_pct"] / 100
        if d["kind"] == "normal":
            lo, hi = (bound if d.get("truncate") else -np.inf), np.inf
        else:
            lo, hi = nom * (1 - d["low_pct"] / 100), nom * (1 + d["high_pct"] / 100)
            lo = max(lo, bound) if d.get("truncate") else lo
        pa, pb = special.ndtr((lo - nom) / sd), special.ndtr((hi - nom) / sd)
        want = np.clip(nom + sd * special.ndtri(pa + u * (pb - pa)), lo, hi)
    # near a truncation bound at 0 both forms lose digits to cancellation: a few ulps of nominal
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=8 * np.spacing(nom))
