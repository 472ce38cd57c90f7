"""Drawing a campaign's sample table, deterministically and independently of chunking.

``draw(spec, start, stop)`` returns rows ``[start, stop)`` of the campaign's design. Row
``i`` depends only on the spec (seed included) and ``i``: ``draw(spec, 0, n)`` equals the
concatenation of ``draw(spec, a, b)`` over any chunking, bitwise.

How the uniforms are made, per sampler (one dimension per continuously dispersed
parameter, in PARAMETER_NAMES order):

- ``random``: a counter-based stream. Sample ``i``, parameter ``j`` (its index in
  ``engine.PARAMETER_NAMES``) uses 64-bit word ``16*i + j`` of the Philox4x64 stream keyed
  by ``seed`` (numpy ``Philox(key=seed)``, advanced to sample ``i``). A parameter's draws
  do not change when other parameters are added or removed (without correlation). The
  top 52 bits give ``u = (k + 0.5) / 2**52``, strictly inside (0, 1).
- ``lhs``: ``scipy.stats.qmc.LatinHypercube(d, scramble=True, rng=seed).random(n_samples)``;
  the design depends on ``n_samples`` (the whole design is built, cached, and sliced).
- ``sobol``: ``scipy.stats.qmc.Sobol(d, scramble=True, bits=30, rng=seed)``, fast-forwarded
  to ``start``; point ``i`` does not depend on ``n_samples``. Points are moved to the
  centres of their 2**-30 cells (+ 2**-31) so that none is 0.
- ``saltelli``: SALib's Saltelli design (``SALib.sample.sobol.sample``, ``calc_second_order=
  False``, ``scramble=True``, ``seed=seed``) on the uniform dispersions' bounds, ``N *
  (D + 2)`` rows in SALib's order (for ``SALib.analyze.sobol.analyze``); built, cached, sliced.

Then, with ``correlation``, the Gaussian copula: ``z = Phi^-1(u)``, ``z' = L z`` with
``L`` the Cholesky factor of the Pearson matrix ``2 sin(pi rho_s / 6)`` (so that the
requested Spearman ``rho_s`` comes out: rank correlation does not change under the
marginals' monotone maps), ``u' = Phi(z')``. Finally each parameter's inverse CDF (the
marginals are listed in :mod:`jobs.spec`): ``scipy.stats`` norm, truncnorm and lognorm
``ppf``; a lognormal truncated below is ``exp`` of a truncnorm in log space.
"""

from __future__ import annotations

import functools
import operator
import warnings
from typing import Iterator

import numpy as np
import pandas as pd
from scipy import special, stats

from gimbal_mc.engine.params import PARAMETER_NAMES, SPEC_BY_NAME
from gimbal_mc.jobs.spec import SALTELLI_SECOND_ORDER, CampaignSpec

#: Philox words reserved per sample for the random sampler (>= the number of parameters).
WORDS_PER_SAMPLE = 16
assert WORDS_PER_SAMPLE >= len(PARAMETER_NAMES) and WORDS_PER_SAMPLE % 4 == 0
_BLOCKS_PER_SAMPLE = WORDS_PER_SAMPLE // 4  # Philox4x64 makes 4 words per counter value
_SUBCHUNK = 1 << 16  # samples per Philox call, bounds the temporary memory
_U_MIN = 2.0**-53
_U_MAX = 1.0 - 2.0**-53
_SOBOL_BITS = 30


# --------------------------------------------------------------------------- uniforms

def _random_uniforms(seed: int, columns: list[int], start: int, stop: int) -> np.ndarray:
    n = stop - start
    out = np.empty((n, len(columns)), dtype=np.float64)
    bg = np.random.Philox(key=seed)
    bg.advance(_BLOCKS_PER_SAMPLE * start)
    cols = np.asarray(columns, dtype=np.intp)
    for a in range(0, n, _SUBCHUNK):
        b = min(a + _SUBCHUNK, n)
        raw = bg.random_raw(WORDS_PER_SAMPLE * (b - a)).reshape(b - a, WORDS_PER_SAMPLE)[:, cols]
        out[a:b] = ((raw >> np.uint64(12)).astype(np.float64) + 0.5) * 2.0**-52
    return out


def _qmc_engine(cls: type, d: int, seed: int, **kw):
    try:
        return cls(d, rng=seed, **kw)  # scipy >= 1.15
    except TypeError:
        return cls(d, seed=seed, **kw)


@functools.lru_cache(maxsize=2)
def _lhs_design(seed: int, n: int, d: int) -> np.ndarray:
    from scipy.stats import qmc

    u = _qmc_engine(qmc.LatinHypercube, d, seed, scramble=True).random(n)
    u = np.clip(u, _U_MIN, _U_MAX)
    u.setflags(write=False)
    return u


def _sobol_uniforms(seed: int, d: int, start: int, stop: int) -> np.ndarray:
    from scipy.stats import qmc

    eng = _qmc_engine(qmc.Sobol, d, seed, scramble=True, bits=_SOBOL_BITS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "balance properties ... power of 2"
        if start:
            eng.fast_forward(start)
        u = eng.random(stop - start)
    return u + 2.0 ** -(_SOBOL_BITS + 1)


@functools.lru_cache(maxsize=2)
def _saltelli_design(seed: int, n: int, names: tuple[str, ...], bounds: tuple[tuple[float, float], ...]) -> np.ndarray:
    problem = {"num_vars": len(names), "names": list(names), "bounds": [list(b) for b in bounds]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SALib: "N should be a power of 2"; scipy seed/rng deprecations
        try:
            from SALib.sample import sobol as salib_sobol

            x = salib_sobol.sample(problem, n, calc_second_order=SALTELLI_SECOND_ORDER, scramble=True, seed=seed)
        except (ImportError, AttributeError):  # SALib < 1.4.6
            from SALib.sample import saltelli

            x = saltelli.sample(problem, n, calc_second_order=SALTELLI_SECOND_ORDER, seed=seed)
    x = np.ascontiguousarray(x, dtype=np.float64)
    x.setflags(write=False)
    return x


# --------------------------------------------------------------------------- marginals

def uniform_bounds(spec: CampaignSpec, name: str) -> tuple[float, float]:
    """Support of a uniform dispersion (after truncation to the physical range)."""
    return spec.uniform_bounds(name)


def _guard(name: str, x: np.ndarray) -> np.ndarray:
    """Keep round-off from stepping over the physical bound of a truncated marginal."""
    ps = SPEC_BY_NAME[name]
    if ps.lower == -np.inf:
        return x
    floor = np.nextafter(ps.lower, np.inf) if ps.strict else ps.lower
    return np.maximum(x, floor)


def _ppf(spec: CampaignSpec, name: str, u: np.ndarray) -> np.ndarray:
    """The marginal inverse CDF of a continuous dispersion."""
    d = spec.dispersions[name]
    nom = spec.nominal()[name]
    bound = SPEC_BY_NAME[name].lower
    if d.kind == "uniform":
        lo, hi = uniform_bounds(spec, name)
        x = np.minimum(lo + u * (hi - lo), hi)
    elif d.kind in ("normal", "truncnormal"):
        sd = nom * d.sigma_pct / 100
        if d.kind == "normal":
            lo, hi = (bound if d.truncate else -np.inf), np.inf
        else:
            lo, hi = nom * (1 - d.low_pct / 100), nom * (1 + d.high_pct / 100)
            if d.truncate:
                lo = max(lo, bound)
        if lo == -np.inf:
            x = stats.norm.ppf(u, loc=nom, scale=sd)
        else:
            x = np.clip(stats.truncnorm.ppf(u, (lo - nom) / sd, (hi - nom) / sd, loc=nom, scale=sd), lo, hi)
    elif d.kind == "lognormal":
        s = d.sigma_pct / 100
        if d.truncate and bound > 0:
            # a lognormal truncated below is the exponential of a normal truncated below
            x = np.exp(stats.truncnorm.ppf(u, (np.log(bound) - np.log(nom)) / s, np.inf, loc=np.log(nom), scale=s))
        else:
            x = stats.lognorm.ppf(u, s, scale=nom)
    else:  # pragma: no cover - the spec admits no other continuous kind
        raise AssertionError(d.kind)
    return _guard(name, x)


def _copula(spec: CampaignSpec, params: tuple[str, ...], u: np.ndarray) -> np.ndarray:
    # Written out rather than scipy.stats.multivariate_normal/norm.cdf of a matrix product:
    # a BLAS mat-mul sums in an order that depends on the batch shape and thread count, and
    # row i must be bitwise the same whatever chunk it is drawn in (tests/jobs/test_sampling.py).
    corr = spec.correlation
    if corr is None:
        return u
    cols = [params.index(p) for p in corr.params]
    chol = corr.cholesky()
    z = special.ndtri(u[:, cols])
    u = u.copy()
    for r, c in enumerate(cols):  # z' = L z, summed in a fixed order (no BLAS: bitwise chunk invariance)
        acc = chol[r, 0] * z[:, 0]
        for k in range(1, r + 1):
            acc = acc + chol[r, k] * z[:, k]
        u[:, c] = np.clip(special.ndtr(acc), _U_MIN, _U_MAX)
    return u


# --------------------------------------------------------------------------- designs

def _design_cases(spec: CampaignSpec) -> tuple[list[str], list[dict[str, float]]]:
    """Labels and parameter changes of a one_at_a_time design."""
    nominal = spec.nominal()
    labels, changes = ["nominal"], [{}]
    for p in spec.design_params():
        for level in spec.dispersions[p].level_list():
            labels.append(_level_label(p, level))
            changes.append({p: nominal[p] * (1 + level / 100)})
    return labels, changes


def _level_label(p: str, level: float) -> str:
    return f"{p}{level:+g}%"


def _draw_design(spec: CampaignSpec, start: int, stop: int) -> tuple[list[str], dict[str, np.ndarray]]:
    nominal = spec.nominal()
    params = spec.design_params()
    n = stop - start
    if spec.design == "nominal":
        return ["nominal"] * n, {}
    if spec.design == "one_at_a_time":
        labels, changes = _design_cases(spec)
        values = {p: np.array([changes[i].get(p, nominal[p]) for i in range(start, stop)], dtype=np.float64)
                  for p in params}
        return labels[start:stop], values
    # grid: mixed-radix index, the last parameter fastest
    levels = [spec.dispersions[p].pct_values for p in params]
    idx = np.arange(start, stop, dtype=np.int64)
    digits: dict[str, np.ndarray] = {}
    for p, lv in zip(reversed(params), reversed(levels)):
        digits[p] = idx % len(lv)
        idx = idx // len(lv)
    values = {p: nominal[p] * (1 + np.asarray(lv, dtype=np.float64)[digits[p]] / 100) for p, lv in zip(params, levels)}
    labels = [",".join(_level_label(p, lv[digits[p][r]]) for p, lv in zip(params, levels)) for r in range(n)]
    return labels, values


# --------------------------------------------------------------------------- draw

def draw(spec: CampaignSpec, start: int = 0, stop: int | None = None) -> pd.DataFrame:
    """Rows ``[start, stop)`` of the campaign's sample table (default: the whole design).

    Columns: ``sample`` (the row number ``i``), ``case`` (one_at_a_time, grid and nominal
    designs only), then one column per parameter named in ``spec.dispersions`` (fixed ones
    included), PARAMETER_NAMES order: ``df[spec.parameter_columns()]`` is what
    ``engine.simulate`` takes. The index is ``range(start, stop)``. With adaptive stopping
    ``stop`` may go up to ``adaptive.max_samples``.
    """
    start = operator.index(start)
    stop = spec.design_size() if stop is None else operator.index(stop)
    limit = spec.max_size()
    if not 0 <= start <= stop <= limit:
        raise ValueError(f"draw: need 0 <= start <= stop <= {limit}, got start={start}, stop={stop}")
    if spec.levels_pct is not None:
        return _draw_sweep(spec, start, stop)
    n = stop - start
    columns: dict[str, object] = {"sample": np.arange(start, stop, dtype=np.int64)}
    values: dict[str, np.ndarray] = {}
    design = spec.design
    if design != "sampled":
        labels, values = _draw_design(spec, start, stop)
        columns["case"] = np.array(labels, dtype=object)
    else:
        params = spec.dispersed_params()
        if spec.sampler == "saltelli":
            bounds = tuple(uniform_bounds(spec, p) for p in params)
            x = _saltelli_design(spec.seed, spec.n_samples, params, bounds)[start:stop]
            values = {p: _guard(p, x[:, j].copy()) for j, p in enumerate(params)}
        else:
            if spec.sampler == "random":
                u = _random_uniforms(spec.seed, [PARAMETER_NAMES.index(p) for p in params], start, stop)
            elif spec.sampler == "lhs":
                u = np.array(_lhs_design(spec.seed, spec.n_samples, len(params))[start:stop])
            else:
                u = _sobol_uniforms(spec.seed, len(params), start, stop)
            u = _copula(spec, params, u)
            values = {p: _ppf(spec, p, np.ascontiguousarray(u[:, j])) for j, p in enumerate(params)}
    for p, v in spec.fixed_params().items():
        values[p] = np.full(n, v, dtype=np.float64)
    for p in spec.parameter_columns():
        columns[p] = values[p]
    return pd.DataFrame(columns, index=pd.RangeIndex(start, stop))


def _draw_sweep(spec: CampaignSpec, start: int, stop: int) -> pd.DataFrame:
    """Rows [start, stop) of a level sweep: row i is draw i % n_samples of level i // n_samples,
    with a ``level_pct`` column after ``sample``."""
    n = spec.n_samples
    nominal = spec.nominal()
    fixed = spec.fixed_params()
    frames = []
    for k, level in enumerate(spec.levels_pct):
        lo, hi = max(start, k * n), min(stop, (k + 1) * n)
        if lo >= hi:
            continue
        if level == 0:
            frame = pd.DataFrame({p: np.full(hi - lo, fixed.get(p, nominal[p]), dtype=np.float64)
                                  for p in spec.parameter_columns()})
        else:
            frame = draw(spec.at_level(level), lo - k * n, hi - k * n).drop(columns="sample")
        frame.insert(0, "level_pct", np.full(hi - lo, level, dtype=np.float64))
        frame.insert(0, "sample", np.arange(lo, hi, dtype=np.int64))
        frames.append(frame.reset_index(drop=True))
    if not frames:
        cols = {"sample": np.empty(0, np.int64), "level_pct": np.empty(0)} | {p: np.empty(0) for p in
                                                                            spec.parameter_columns()}
        return pd.DataFrame(cols, index=pd.RangeIndex(start, stop))
    out = pd.concat(frames, ignore_index=True)
    out.index = pd.RangeIndex(start, stop)
    return out


def chunks(spec: CampaignSpec, chunk_size: int, start: int = 0, stop: int | None = None) -> Iterator[pd.DataFrame]:
    """``draw`` in chunks of ``chunk_size`` rows over ``[start, stop)``."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    stop = spec.design_size() if stop is None else stop
    for a in range(start, stop, chunk_size):
        yield draw(spec, a, min(a + chunk_size, stop))


__all__ = ["draw", "chunks", "uniform_bounds", "WORDS_PER_SAMPLE"]
