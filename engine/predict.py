"""Sensitivity-based prediction: the response at dispersed parameters without simulating.

One nominal run in jets (engine.closed_loop) gives, on a fixed output grid, beta and
its exact closed-loop derivatives with respect to a subset of alpha = (K_V, T_C, T_DL).
A dispersed sample alpha0 + d is then predicted by the Taylor polynomial

    beta(t; alpha0 + d) ~ beta(t) + S(t) d                  (order 1)
                          + 1/2 d' H(t) d                   (order 2)

and the step metrics are computed from the predicted trajectory with the definitions of
engine.metrics (docs/MODEL.md): overshoot from the maximum, rise time from the 10% and
90% crossings, settling times from the last exit from the band, each crossing located
by the same cubic Hermite interpolation (predicted beta and beta_dot at the two ends of
an integrator step) as the online metrics. The batch kernel advances LANES samples
together over a coarse scan grid (the lanes are the inner, vectorised loop), which
only brackets each event; the event itself is then found on the every-step grid. The
memory is O(n_samples) for the output, never O(n_samples x grid).

The polynomial is a weighted sum of basis columns: for a sample, w = [1, d_1..d_m]
(order 1) then, for order 2, one weight per upper-triangle pair (i <= j) of the
Hessian, 1/2 d_i^2 on the diagonal and d_i d_j off it (d' H d counts each off-diagonal
entry twice). At d = 0 every weight but the first is zero, so the prediction is the
nominal trajectory bit for bit.

Where the response switches (stick, breakaway) the jets are carried across the switch
to second order, but a dispersed sample that sticks where the nominal does not (or the
reverse) follows another branch of a non-smooth map: no Taylor polynomial converges
there, and the prediction error does not shrink with the order (jobs.studies.validity shows by
how much).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from gimbal_mc.engine._jit import borrow, inline, njit, pjit, prange
from gimbal_mc.engine.metrics import BANDS, hermite_peak
from gimbal_mc.engine.params import DEFAULT_PRESET, SENSITIVITY_PARAMS, ParameterError, Parameters, make_options

#: Metrics predicted from a trajectory (the subset of METRIC_NAMES that depends on beta alone).
PREDICTED_METRICS = ("overshoot_pct", "peak_time_s", "rise_time_s", "settling_time_2pct_s",
                     "settling_time_5pct_s", "steady_state_error_rad")
#: Default scan grid: every GRID_STEPS-th integrator step (1 s at dt_s = 0.05 s). The scan
#: only finds the grid interval of each event (peak, 10%/90% crossings, last band
#: exit); the value is then found on the every-step grid around it, so the metrics
#: equal those of an every-step scan (tests/engine/test_predict.py, 50% dispersions)
#: unless the response leaves a band and comes back within one scan interval.
GRID_STEPS = 20

P_OVERSHOOT, P_PEAK_TIME, P_RISE, P_TS2, P_TS5, P_SSE = range(6)
N_PREDICTED = 6


def pair_list(m: int) -> list[tuple[int, int]]:
    """Upper-triangle pairs (i <= j) of an m x m Hessian, in the jets' order."""
    return [(i, j) for i in range(m) for j in range(i, m)]


@dataclass(frozen=True)
class PredictionBasis:
    """The nominal run and its closed-loop sensitivities on a fixed grid.

    ``beta`` and ``beta_dot``: (n_grid, K) float64, time-major; column 0 the nominal
    value (rad, rad/s), columns 1..m the first derivatives d/d params[i] (per unit of
    the parameter), then (order 2) the m(m+1)/2 second derivatives of
    :func:`pair_list`. ``t_s``: (n_grid,) grid times, s. The ``fine_*`` arrays are
    the same on every integrator step (dt_s); the scan grid is the fine rows
    ``fine_index`` (every dt_out_s, and the last step).
    """

    params: tuple[str, ...]
    order: int
    nominal: Parameters
    step_rad: float
    t_s: np.ndarray
    beta: np.ndarray
    beta_dot: np.ndarray
    nominal_stick_count: int
    nominal_event_count: int
    fine_t_s: np.ndarray
    fine_beta: np.ndarray
    fine_beta_dot: np.ndarray
    fine_index: np.ndarray
    nominal_metrics: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """False when the nominal run failed (non-finite values): every prediction is NaN."""
        return bool(np.isfinite(self.fine_beta).all() and np.isfinite(self.fine_beta_dot).all())

    def n_columns(self, order: int) -> int:
        m = len(self.params)
        return 1 + m + (m * (m + 1) // 2 if order == 2 else 0)

    def nominal_values(self) -> np.ndarray:
        return np.array([getattr(self.nominal, a) for a in self.params])


def prediction_basis(params: Parameters | Mapping[str, float] | None = None, *, preset: str | Parameters = DEFAULT_PRESET,
                     gain: float | None = None, t_end_s: float = 150.0, dt_out_s: float | None = None,
                     sensitivity_params: Sequence[str] = SENSITIVITY_PARAMS, order: int = 2,
                     **options: Any) -> PredictionBasis:
    """Run the nominal case once in jets and keep what a prediction needs.

    Arguments as :func:`engine.trajectory`; ``dt_out_s``, the scan grid, defaults to
    GRID_STEPS x dt_s (a multiple of dt_s). The run itself is recorded on every step.
    """
    from gimbal_mc.engine.simulate import _with_preset_options, resolve_parameters, simulate, trajectory

    options = _with_preset_options(preset, options)
    names = tuple(sensitivity_params)
    if not names or len(set(names)) != len(names) or any(a not in SENSITIVITY_PARAMS for a in names):
        raise ParameterError("sensitivity_params", f"got {list(names)!r}",
                             "a non-empty subset of " + ", ".join(SENSITIVITY_PARAMS) + " without repeats")
    names = tuple(a for a in SENSITIVITY_PARAMS if a in names)
    opts = make_options(t_end_s=t_end_s, **options)
    stride = GRID_STEPS if dt_out_s is None else int(round(dt_out_s / opts.dt_s))
    if dt_out_s is not None and (stride < 1 or abs(stride * opts.dt_s - dt_out_s) > 1e-9 * dt_out_s):
        raise ParameterError("dt_out_s", f"{dt_out_s} is not a multiple of dt_s={opts.dt_s}",
                             f"a multiple of {opts.dt_s}")
    p = resolve_parameters(params, preset, gain)
    df = trajectory(p, t_end_s=t_end_s, dt_out_s=opts.dt_s, sensitivity="closed_loop", sensitivity_params=names,
                    order=order, **options)
    n_fine = len(df)
    index = np.arange(0, n_fine, stride, dtype=np.int64)
    if index[-1] != n_fine - 1:
        index = np.append(index, n_fine - 1)
    m = len(names)
    cols = {}
    for state, value in (("beta", "beta_rad"), ("beta_dot", "beta_dot_rad_s")):
        c = [value] + [f"d{state}_d{a}" for a in names]
        if order == 2:
            c += [f"d2{state}_d{names[i]}_d{names[j]}" for i, j in pair_list(m)]
        cols[state] = np.ascontiguousarray(df[c].to_numpy(dtype=np.float64))
    nominal = simulate({k: [v] for k, v in p.as_dict().items()}, preset=p, t_end_s=t_end_s, **options)
    row = nominal.iloc[0]
    t_fine = df["t_s"].to_numpy(dtype=np.float64)
    return PredictionBasis(
        params=names, order=order, nominal=p, step_rad=opts.step_rad, t_s=t_fine[index],
        beta=np.ascontiguousarray(cols["beta"][index]), beta_dot=np.ascontiguousarray(cols["beta_dot"][index]),
        nominal_stick_count=0 if pd.isna(row["stick_count"]) else int(row["stick_count"]),
        nominal_event_count=int(row["event_count"]), fine_t_s=t_fine,
        fine_beta=cols["beta"],
        fine_beta_dot=cols["beta_dot"], fine_index=index, nominal_metrics={k: float(row[k]) for k in PREDICTED_METRICS})


def delta_table(basis: PredictionBasis, deltas: Any, relative: bool = False) -> np.ndarray:
    """(n, m) absolute deltas in basis.params order from a DataFrame or mapping of arrays.

    A parameter the basis differentiates but ``deltas`` omits has delta 0. With
    ``relative=True`` the values are fractions of the nominal value (0.1 = +10%).
    """
    if hasattr(deltas, "columns"):
        columns = {str(c): deltas[c].to_numpy() for c in deltas.columns}
    else:
        columns = {str(k): np.atleast_1d(np.asarray(v)) for k, v in dict(deltas).items()}
    for name in columns:
        if name not in basis.params:
            raise ParameterError(name, "no sensitivity for this parameter in the basis",
                                 "one of " + ", ".join(basis.params))
    lengths = {len(v) for v in columns.values()}
    if len(lengths) > 1:
        raise ParameterError("deltas", f"columns have different lengths {sorted(lengths)}")
    n = lengths.pop() if lengths else 1
    out = np.zeros((n, len(basis.params)))
    for i, name in enumerate(basis.params):
        if name not in columns:
            continue
        try:
            col = np.asarray(columns[name], dtype=np.float64)
        except (TypeError, ValueError):
            raise ParameterError(name, "delta column is not numeric", "finite numbers") from None
        bad = ~np.isfinite(col)
        if bad.any():
            raise ParameterError(name, f"row {int(np.argmax(bad))}: delta is not finite", "finite numbers")
        out[:, i] = col * getattr(basis.nominal, name) if relative else col
    return out


def _check_order(basis: PredictionBasis, order: int) -> None:
    if order not in (1, 2) or order > basis.order:
        raise ParameterError("order", f"got {order!r}", "1" if basis.order == 1 else "1 or 2")


def predict(deltas: Any, *, basis: PredictionBasis | None = None, order: int = 2, relative: bool = False,
            **basis_args: Any) -> pd.DataFrame:
    """Predicted step metrics at nominal + deltas, one row per sample in input order.

    ``deltas``: DataFrame or mapping of arrays keyed by parameter symbol (a subset of the
    basis' params), in the parameters' own units (in-lbf-s/rad for K_V, in-lbf for T_C
    and T_DL), or fractions of nominal with ``relative=True``. ``basis``: from
    :func:`prediction_basis`; when None it is built from ``basis_args`` (its
    arguments). Columns: PREDICTED_METRICS (NaN settling time where the predicted
    trajectory ends outside the band, as the simulation's).
    """
    if basis is None:
        basis_args.setdefault("order", order)
        basis = prediction_basis(**basis_args)
    elif basis_args:
        raise ParameterError(next(iter(basis_args)), "given together with basis", "basis or its arguments")
    _check_order(basis, order)
    d = delta_table(basis, deltas, relative)
    out = np.full((d.shape[0], N_PREDICTED), np.nan)
    if basis.ok and d.shape[0]:
        predict_metrics(basis, d, order, out)
    df = pd.DataFrame(out, columns=list(PREDICTED_METRICS))
    if hasattr(deltas, "index"):
        df.index = deltas.index
    return df


def predict_trajectories(deltas: Any, *, basis: PredictionBasis, order: int = 2,
                         relative: bool = False) -> np.ndarray:
    """Predicted beta (rad) on basis.t_s: (n_samples, n_grid). For a few thousand
    samples (validation); :func:`predict` never materialises this array."""
    _check_order(basis, order)
    d = delta_table(basis, deltas, relative)
    w = weights(d, order)
    k = w.shape[1]
    out = np.empty((d.shape[0], basis.t_s.shape[0]))
    _trajectories(basis.beta, np.ascontiguousarray(w), k, out)
    return out


def weights(d: np.ndarray, order: int) -> np.ndarray:
    """(n, K) basis weights of absolute deltas d (n, m): see the module docstring."""
    n, m = d.shape
    cols = [np.ones(n)] + [d[:, i] for i in range(m)]
    if order == 2:
        cols += [0.5 * d[:, i] * d[:, i] if i == j else d[:, i] * d[:, j] for i, j in pair_list(m)]
    return np.column_stack(cols)


# ------------------------------------------------------------------ kernels

@inline
def _sample_weights(d, s, order, w):
    m = d.shape[1]
    w[0] = 1.0
    for i in range(m):
        w[1 + i] = d[s, i]
    if order == 2:
        q = 1 + m
        for i in range(m):
            for j in range(i, m):
                w[q] = 0.5 * d[s, i] * d[s, i] if i == j else d[s, i] * d[s, j]
                q += 1


@inline
def _value(basis, row, w, k):
    # a fixed summation order, so a sample's value does not depend on the batch; two
    # interleaved partial sums halve the chain of dependent additions
    acc0 = basis[row, 0] * w[0]
    acc1 = 0.0
    q = 1
    while q + 1 < k:
        acc1 += basis[row, q] * w[q]
        acc0 += basis[row, q + 1] * w[q + 1]
        q += 2
    if q < k:
        acc1 += basis[row, q] * w[q]
    return acc0 + acc1


@njit
def _trajectories(basis, w, k, out):
    # the kernel's own sums: these are the values the metrics are read from
    for s in range(w.shape[0]):
        ws = w[s]
        for row in range(basis.shape[0]):
            out[s, row] = _value(basis, row, ws, k)


WINDOW = 3  # fine rows searched on each side of a coarse estimate


@inline
def _fine_row_near(ft, f0, f1, t_est):
    """The fine row at or before t_est, within [f0, f1 - 1] (the fine grid is uniform
    but for its last step, so the row follows from the time)."""
    h = ft[f0 + 1] - ft[f0]
    g = f0 + int((t_est - ft[f0]) / h) if h > 0.0 and t_est > ft[f0] else f0
    return min(max(g, f0), f1 - 1)


@inline
def _linear_estimate(t0, t1, b0, b1, level):
    return t0 + (level - b0) / (b1 - b0) * (t1 - t0) if b1 != b0 else t0


@borrow
def _rise_crossing(basis, dbasis, t, fbasis, fdbasis, ft, fidx, w, k, j, sgn, level):
    """First crossing of ``level`` in the coarse interval [j - 1, j], on the fine grid:
    the coarse chord says where; WINDOW fine rows around it are searched, all of
    the interval when that window does not start below the level."""
    f0 = fidx[j - 1]
    f1 = fidx[j]
    t_est = _linear_estimate(t[j - 1], t[j], _value(basis, j - 1, w, k), _value(basis, j, w, k), level)
    g = _fine_row_near(ft, f0, f1, t_est)
    lo = max(g - WINDOW, f0)
    hi = min(g + WINDOW + 1, f1)
    if lo == f0 or sgn * _value(fbasis, lo, w, k) < sgn * level:
        res = _first_crossing(fbasis, fdbasis, ft, w, k, lo, hi, sgn, level)
        if not math.isnan(res):
            return res
    return _first_crossing(fbasis, fdbasis, ft, w, k, f0, f1, sgn, level)


@borrow
def _settling(basis, dbasis, t, fbasis, fdbasis, ft, fidx, w, k, j, r, band):
    """Last entry into the band in the coarse interval [j (outside), j + 1 (inside)],
    on the fine grid, searched around the coarse chord's entry as above."""
    f0 = fidx[j]
    f1 = fidx[j + 1]
    b0 = _value(basis, j, w, k)
    level = r * (1.0 + band) if b0 / r > 1.0 else r * (1.0 - band)
    t_est = _linear_estimate(t[j], t[j + 1], b0, _value(basis, j + 1, w, k), level)
    g = _fine_row_near(ft, f0, f1, t_est)
    lo = max(g - WINDOW, f0)
    hi = min(g + WINDOW + 1, f1)
    half = band * abs(r)
    if abs(r - _value(fbasis, lo, w, k)) > half and (hi == f1 or abs(r - _value(fbasis, hi, w, k)) <= half):
        return _band_entry(fbasis, fdbasis, ft, w, k, lo, hi, r, band)
    return _band_entry(fbasis, fdbasis, ft, w, k, f0, f1, r, band)


LANES = 128  # samples advanced together: the inner loops over lanes vectorise (no reduction)
BLOCK = 8 * LANES  # samples per parallel task


@inline
def _lane_values(basis, wl, k, row, nl, vals, odd):
    """vals[l] = _value(basis, row, wl[:, l], k) for the nl lanes (the same summation
    order, so the scan and the event location agree to the bit); odd: scratch."""
    c = basis[row, 0]
    for lane in range(nl):
        vals[lane] = c * wl[0, lane]
        odd[lane] = 0.0
    for q in range(1, k):
        c = basis[row, q]
        if q % 2 == 1:
            for lane in range(nl):
                odd[lane] += c * wl[q, lane]
        else:
            for lane in range(nl):
                vals[lane] += c * wl[q, lane]
    for lane in range(nl):
        vals[lane] += odd[lane]


@borrow
def hermite_root(t0, h, b0, b1, w0, w1, level):
    """The instant in [t0, t0+h] where the cubic Hermite interpolant crosses ``level``.

    The same crossing as engine.metrics.hermite_crossing (b0 and b1 bracket the
    level), found by Newton steps kept inside the bracket (bisection when a step
    leaves it): 3 to 5 evaluations instead of 50, which matters a million times over.
    """
    lo, hi = 0.0, 1.0
    f_lo = b0 - level
    th = (level - b0) / (b1 - b0) if b1 != b0 else 0.5
    for _ in range(60):
        t2 = th * th
        t3 = t2 * th
        val = ((2 * t3 - 3 * t2 + 1) * b0 + (t3 - 2 * t2 + th) * h * w0
               + (-2 * t3 + 3 * t2) * b1 + (t3 - t2) * h * w1) - level
        if val == 0.0:
            break
        if (val > 0.0) == (f_lo > 0.0):
            lo = th
        else:
            hi = th
        slope = ((6 * t2 - 6 * th) * b0 + (3 * t2 - 4 * th + 1) * h * w0
                 + (-6 * t2 + 6 * th) * b1 + (3 * t2 - 2 * th) * h * w1)
        nxt = th - val / slope if slope != 0.0 else 0.5 * (lo + hi)
        if abs(nxt - th) <= 1e-14:
            th = nxt
            break
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        if hi - lo <= 1e-14:
            th = nxt
            break
        th = nxt
    return t0 + th * h


@borrow
def _first_crossing(fbasis, fdbasis, ft, w, k, f0, f1, sgn, level):
    """First crossing of ``level`` upwards (in sgn*beta) between fine rows f0 and f1,
    which bracket it: on the step where it happens, by the Hermite interpolant."""
    prev = _value(fbasis, f0, w, k)
    for j in range(f0 + 1, f1 + 1):
        v = _value(fbasis, j, w, k)
        if sgn * prev < sgn * level <= sgn * v:
            return hermite_root(ft[j - 1], ft[j] - ft[j - 1], prev, v, _value(fdbasis, j - 1, w, k),
                                _value(fdbasis, j, w, k), level)
        prev = v
    return math.nan


@borrow
def _band_entry(fbasis, fdbasis, ft, w, k, f0, f1, r, band):
    """Last entry into the band |r - beta| <= band*|r| between fine rows f0 (outside)
    and f1 (inside): the last step that starts outside, by the Hermite interpolant."""
    half = band * abs(r)
    last = f0
    for j in range(f0 + 1, f1):
        if abs(r - _value(fbasis, j, w, k)) > half:
            last = j
    b0 = _value(fbasis, last, w, k)
    b1 = _value(fbasis, last + 1, w, k)
    level = r * (1.0 + band) if b0 / r > 1.0 else r * (1.0 - band)
    return hermite_root(ft[last], ft[last + 1] - ft[last], b0, b1, _value(fdbasis, last, w, k),
                        _value(fdbasis, last + 1, w, k), level)


@borrow
def _metrics_lanes(basis, dbasis, t, fbasis, fdbasis, ft, fidx, wl, k, nl, r, smax, imax, i10, i90, last2, last5, vals,
                   prev, odd, w, out, s0):
    """Metrics of nl predicted trajectories (weights wl[:, lane]) into out[s0 + lane].

    One pass over the grid keeps, per lane, the grid maximum and its row, the first
    rows past 10% and 90% of r and the last rows outside each band; crossings are then
    refined between grid points with the lane's own weights, and the peak on the fine
    grid (fbasis: every step) around the grid maximum: the peak is a reversal, where
    beta'' jumps by 2 T_C / J_A, so an interpolant across it is only O(h^2) accurate.
    """
    n = basis.shape[0]
    ar = abs(r)
    sgn = 1.0 if r > 0.0 else -1.0
    band2 = BANDS[0] * ar
    band5 = BANDS[1] * ar
    lev10 = 0.1 * ar
    lev90 = 0.9 * ar
    _lane_values(basis, wl, k, 0, nl, prev, odd)
    for lane in range(nl):
        v = prev[lane]
        smax[lane] = sgn * v
        imax[lane] = 0.0
        i10[lane] = -1.0
        i90[lane] = -1.0
        last2[lane] = 0.0 if abs(r - v) > band2 else -1.0
        last5[lane] = 0.0 if abs(r - v) > band5 else -1.0
    rising = True  # until every lane has passed 90% of r: afterwards no rise crossing is looked for
    for row in range(1, n):
        _lane_values(basis, wl, k, row, nl, vals, odd)
        fr = float(row)
        if rising:
            pending = 0
            for lane in range(nl):
                sv = sgn * vals[lane]
                sp = sgn * prev[lane]
                c10 = (i10[lane] < 0.0) & (sp < lev10) & (lev10 <= sv)
                i10[lane] = fr if c10 else i10[lane]
                c90 = (i90[lane] < 0.0) & (sp < lev90) & (lev90 <= sv)
                i90[lane] = fr if c90 else i90[lane]
                pending += i90[lane] < 0.0
            rising = pending > 0
        for lane in range(nl):
            v = vals[lane]
            sv = sgn * v
            up = sv > smax[lane]
            smax[lane] = sv if up else smax[lane]
            imax[lane] = fr if up else imax[lane]
            e = abs(r - v)
            last2[lane] = fr if e > band2 else last2[lane]
            last5[lane] = fr if e > band5 else last5[lane]
            prev[lane] = v
    for lane in range(nl):
        for q in range(k):
            w[q] = wl[q, lane]
        s = s0 + lane
        im = int(imax[lane])
        # the peak on the fine grid, over both coarse intervals around the coarse maximum;
        # the first fine row to reach it wins (on a stuck plateau: where the plateau starts)
        nf = fbasis.shape[0]
        f_lo = fidx[max(im - 1, 0)]
        jm = f_lo
        bmax = _value(fbasis, f_lo, w, k)
        for j in range(f_lo + 1, fidx[min(im + 1, n - 1)] + 1):
            v = _value(fbasis, j, w, k)
            if (v - bmax) * r > 0.0:
                bmax = v
                jm = j
        t_pk = ft[jm]
        # the peak between steps: the Hermite interpolant on both neighbouring intervals
        for lo in (jm - 1, jm):
            if lo >= 0 and lo + 1 < nf:
                tp, vp = hermite_peak(ft[lo], ft[lo + 1] - ft[lo], _value(fbasis, lo, w, k),
                                       _value(fbasis, lo + 1, w, k), _value(fdbasis, lo, w, k),
                                       _value(fdbasis, lo + 1, w, k), sgn)
                if (vp - bmax) * r > 0.0:
                    bmax = vp
                    t_pk = tp
        out[s, P_OVERSHOOT] = max(0.0, 100.0 * (bmax - r) / r)
        out[s, P_PEAK_TIME] = t_pk
        j10 = int(i10[lane])
        j90 = int(i90[lane])
        t10 = math.nan
        t90 = math.nan
        if j10 > 0:
            t10 = _rise_crossing(basis, dbasis, t, fbasis, fdbasis, ft, fidx, w, k, j10, sgn, 0.1 * r)
        if j90 > 0:
            t90 = _rise_crossing(basis, dbasis, t, fbasis, fdbasis, ft, fidx, w, k, j90, sgn, 0.9 * r)
        out[s, P_RISE] = t90 - t10
        out[s, P_SSE] = r - prev[lane]
        for slot, last, band in ((P_TS2, last2[lane], BANDS[0]), (P_TS5, last5[lane], BANDS[1])):
            j = int(last)
            if j == n - 1:
                out[s, slot] = math.nan
            elif j < 0:
                out[s, slot] = t[0]
            else:
                out[s, slot] = _settling(basis, dbasis, t, fbasis, fdbasis, ft, fidx, w, k, j, r, band)


@pjit
def _predict_kernel(basis, dbasis, t, fbasis, fdbasis, ft, fidx, d, order, r, out):
    n = d.shape[0]
    m = d.shape[1]
    k = 1 + m + (m * (m + 1) // 2 if order == 2 else 0)
    n_blocks = (n + BLOCK - 1) // BLOCK
    for blk in prange(n_blocks):
        w = np.empty(k)
        wl = np.empty((k, LANES))
        lane_state = np.empty((6, LANES))
        vals = np.empty(LANES)
        prev = np.empty(LANES)
        odd = np.empty(LANES)
        for s0 in range(blk * BLOCK, min(n, (blk + 1) * BLOCK), LANES):
            nl = min(LANES, n - s0)
            for lane in range(nl):
                _sample_weights(d, s0 + lane, order, w)
                for q in range(k):
                    wl[q, lane] = w[q]
            _metrics_lanes(basis, dbasis, t, fbasis, fdbasis, ft, fidx, wl, k, nl, r, lane_state[0], lane_state[1],
                           lane_state[2], lane_state[3], lane_state[4], lane_state[5], vals, prev, odd, w, out,
                           s0)


def predict_metrics(basis: PredictionBasis, d: np.ndarray, order: int, out: np.ndarray) -> None:
    """Kernel entry: deltas d (n, m) absolute, out (n, N_PREDICTED)."""
    _predict_kernel(basis.beta, basis.beta_dot, basis.t_s, basis.fine_beta, basis.fine_beta_dot, basis.fine_t_s,
                    basis.fine_index, np.ascontiguousarray(d, dtype=np.float64), int(order), float(basis.step_rad),
                    out)
