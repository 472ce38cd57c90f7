"""Independent "truth" reference model of the beta gimbal loop (scipy ``solve_ivp``).

This module is a second, deliberately separate code path for exactly the model of
``docs/MODEL.md``. It shares nothing with the fast engine (``engine/integrate.py``,
``plant.py``, ``sensitivity.py``, ``control.py``, ``metrics.py``): only the parameter
containers of :mod:`engine.params` are imported. The right-hand side, the control law,
the plant-form filter, the stick-slip logic and every metric are written again here, so
that agreement between the two is evidence, not an echo.

Integration
-----------
An adaptive implicit solver (``Radau`` by default, rtol 1e-10, atol 1e-12 scaled per state)
integrates the augmented state

    y = [I_M, beta, beta_dot, T_D, z, (P_I_M, P_beta, P_beta_dot, P_T_D), Q_iae, Q_ise, Q_energy]

where P (present only when ``K_s != 0``) is the plant-form filter dX/d(feedback_param) that
is fed back, and the Q are quadrature states for the integrals of |e|, e^2 and V_M^2
(``quadratic_cost = q*Q_ise + r*Q_energy`` exactly).

Hybrid modes and how events are decided
----------------------------------------
The friction mode is ``s`` = +1 / -1 (slipping in that direction) or 0 (stuck). Each
integration segment keeps ``s`` fixed, so its right-hand side is smooth, and ends at the
first terminal event, located by ``solve_ivp`` (Brent's method on the step's dense
interpolant). The integration then restarts from the event state.

* Slipping with ``s``: event ``beta_dot = 0`` with direction ``-s`` (``beta_dot`` leaving
  the sign ``s``). At it ``beta_dot`` is set to 0 exactly and the net torque
  ``N = K_T*I_M - T_D`` decides: ``|N| <= max(T_S, T_C)`` -> **stick** (s = 0), otherwise
  **reverse** (s = sgn N, which is -s whenever the event is genuine).
* Slipping with a velocity band ``b > 0`` (``stick_band_rad_s``): the event
  ``s*beta_dot - b`` crossing downward while armed (the rate has been above the band since
  the last reversal, breakaway or band event), upward while not (it arms the band). At a
  downward crossing, ``|N| <= T_S_eff`` -> **stick** with ``beta_dot`` set to 0; otherwise
  the band disarms and slipping goes on to ``beta_dot = 0``.
* Stuck: events ``N - T_S_eff`` and ``-N - T_S_eff`` crossing upward (two smooth functions
  rather than the kinked ``|N| - T_S_eff``, so ``T_S_eff = 0`` works and the event names
  the direction). At either: **breakaway** with ``s = sgn N`` and ``beta_dot = 0``.
  Before a stuck segment starts, the breakaway test is also made directly (``|N| >
  T_S_eff``, or on the limit and rising): this covers t = 0 with ``T_S_eff = 0`` or with
  the derivative impulse, and sticking exactly on the limit.
* Every event carries a direction and the segment restarts exactly on the event surface
  (``beta_dot = 0`` is written exactly), so the event just handled is not found again at
  the start of the next segment: ``solve_ivp`` only reports a sign change towards the
  requested direction, and the function starts at 0 moving away from it.

Two more event families only split segments so that each segment's integrand is smooth
(they change nothing in the state and are not reported in ``events``):

* ``beta = step_rad`` crossings while slipping towards the target (|e| has a kink there);
  ``beta`` is monotone within a slip segment, so at most one per segment;
* with a voltage or current limit, crossings of ``V_cmd`` with the bounds of the applied
  voltage (``+-v_limit_V``, narrowed by the current limit to ``K_BEMF*beta_dot +-
  R_M*i_limit_A``; the clip has kinks there); the saturation side is tracked as a mode so
  each crossing has a direction.

Outputs and metrics
-------------------
States on ``t_out`` come from each segment's dense output evaluated at the ``t_out``
points inside that segment. Metrics are computed from the dense solution, not the grid:
beta is monotone within every segment (``beta_dot`` keeps the sign ``s``), so the maximum
of beta is attained at a segment boundary (a ``beta_dot = 0`` event or t_end); the 10%/90%
rise crossings and the settling-band crossings are found per segment by ``brentq`` on the
dense interpolant; ``peak_voltage_V`` / ``peak_current_A`` are maxima of the dense
solution (sampled at every solver step and ``t_out`` point, refined by bounded scalar
search). The impulse of ``derivative="error"`` (no limit) enters as ``I_M(0+) =
Kd*step_rad/L_M``; the Dirac voltage itself is not counted in ``peak_voltage_V`` or the
voltage integrals (it would make them infinite).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, minimize_scalar

from gimbal_mc.engine.params import STATE_NAMES, Parameters, SimOptions

__all__ = [
    "ReferenceResult",
    "reference_run",
    "REFERENCE_STATE_COLUMNS",
    "REFERENCE_METRIC_NAMES",
    "REFERENCE_EVENT_KINDS",
]

#: Columns of :attr:`ReferenceResult.states` (V_M_V is the voltage after the limit).
REFERENCE_STATE_COLUMNS: tuple[str, ...] = ("I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V")
#: Keys of :attr:`ReferenceResult.metrics`.
REFERENCE_METRIC_NAMES: tuple[str, ...] = (
    "overshoot_pct", "peak_time_s", "rise_time_s", "settling_time_2pct_s", "settling_time_5pct_s",
    "steady_state_error_rad", "iae", "ise", "control_energy_V2s", "quadratic_cost",
    "peak_voltage_V", "peak_current_A", "stick_count", "time_stuck_s",
)
#: Kinds of the friction events listed in :attr:`ReferenceResult.events`.
REFERENCE_EVENT_KINDS: tuple[str, ...] = ("stick", "reverse", "breakaway")

# indices in the augmented state
_I, _B, _W, _TD, _Z = 0, 1, 2, 3, 4
_P0 = 5
_FROZEN = [_B, _W, _TD]  # states that do not move while stuck


def _sgn(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@dataclass
class _Segment:
    t0: float
    t1: float
    s: int  # friction mode during the segment: +1, -1 slipping; 0 stuck
    sol: Any  # OdeSolution (None for a zero-length segment)
    y0: np.ndarray
    y1: np.ndarray

    def __call__(self, t):
        if self.sol is None:
            t = np.asarray(t, dtype=float)
            return self.y0.copy() if t.ndim == 0 else np.repeat(self.y0[:, None], t.size, axis=1)
        y = self.sol(t)
        if self.s == 0:  # frozen while stuck: exact, whatever the interpolant's round-off
            if y.ndim == 1:
                y[_FROZEN] = self.y0[_FROZEN]
            else:
                y[_FROZEN, :] = self.y0[_FROZEN, None]
        return y


@dataclass
class ReferenceResult:
    """Output of :func:`reference_run`.

    ``t_s``: output grid; ``states``: arrays on ``t_s`` (REFERENCE_STATE_COLUMNS, plus
    ``z_rad_s``, the integrator, and ``mode``, the friction mode s in effect at each point);
    ``events``: friction events ``(t_s, kind)``; ``metrics``: REFERENCE_METRIC_NAMES;
    ``status``: ``ok``, ``unsettled_2pct``, ``unsettled``, ``diverged``, ``nonfinite`` or
    ``event_limit``; ``info``: solver counters and wall time.
    """

    t_s: np.ndarray
    states: dict[str, np.ndarray]
    events: list[tuple[float, str]]
    metrics: dict[str, float]
    status: str = "ok"
    info: dict[str, Any] = field(default_factory=dict)
    _segments: list[_Segment] = field(default_factory=list, repr=False)
    _model: Any = field(default=None, repr=False)

    def state_at(self, t: Any) -> dict[str, np.ndarray]:
        """The dense solution at arbitrary times in [0, t_end] (same columns as ``states``)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        order = np.argsort(t, kind="stable")
        ys, modes = _evaluate_segments(self._segments, t[order], self._model.n_state)
        out = self._model.columns(ys, modes)
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        return {k: v[inv] for k, v in out.items()}


class _Model:
    """The model of docs/MODEL.md for one parameter set, as plain Python closures."""

    def __init__(self, params: Parameters, options: SimOptions):
        self.p = params
        self.o = options
        self.r = float(options.step_rad)
        self.vlim = float(options.v_limit_V)
        # the current limit clamps V_M to K_BEMF*beta_dot +- R_M*i_limit_A (docs/MODEL.md)
        self.ilim = float(options.i_limit_A)
        self.current_limited = math.isfinite(self.ilim)
        self.limited = math.isfinite(self.vlim) or self.current_limited
        self.has_P = params.K_s != 0.0
        self.fb_param = options.feedback_param
        self.fb_state = STATE_NAMES.index(options.feedback_state)
        self.T_eff = max(params.T_S, params.T_C)
        self.band = float(options.stick_band_rad_s)  # Karnopp velocity band, rad/s (0: exact)
        n = 5 + (4 if self.has_P else 0)
        # derivative filter Kd*s/(1 + s/N): D = Kd*N*(d - x_D), dx_D/dt = N*(d - x_D), with
        # d = e (derivative on the error) or -beta (on the measured angle); N = inf: ideal
        self.N_d = float(options.derivative_filter_N)
        self.filtered = math.isfinite(self.N_d)
        self.on_error = options.derivative == "error"
        self.xd = n if self.filtered else -1
        n += 1 if self.filtered else 0
        self.q_iae, self.q_ise, self.q_en = n, n + 1, n + 2
        self.n_state = n + 3
        # back-calculation gain (the term is 0 without a limit; Ki = 0 leaves z unused)
        self.aw = 1.0 / (params.Ki * options.anti_windup_time_s) if (self.limited and params.Ki > 0) else 0.0

    # ---------------------------------------------------------------- initial state
    def initial_state(self) -> np.ndarray:
        y = np.zeros(self.n_state)
        if self.o.derivative == "error" and not self.limited and not self.filtered:
            y[_I] = self.p.Kd * self.r / self.p.L_M
        return y

    def scale(self) -> np.ndarray:
        """Typical magnitudes, multiplied by ``atol`` to give per-state absolute tolerances."""
        p, r = self.p, abs(self.r)
        i_scale = max(r * p.Kp / p.R_M, p.T_DL / p.K_T, 1.0)
        sc = [i_scale, r, r, p.T_DL, r]
        if self.has_P:
            sc += [r / p.J_A] * 4
        if self.filtered:
            sc += [r]
        v_scale = max(r * p.Kp, 1.0)
        if math.isfinite(self.vlim):
            v_scale = min(v_scale, self.vlim)
        sc += [r, r * r, v_scale * v_scale]
        return np.asarray(sc, dtype=float)

    # ---------------------------------------------------------------- control law
    def v_cmd(self, y) -> Any:
        """V_cmd (before the limit) for a state vector or an (n_state, k) array."""
        p = self.p
        if self.filtered:
            d = (self.r - y[_B]) if self.on_error else -y[_B]
            v = p.Kp * (self.r - y[_B]) + p.Ki * y[_Z] + p.Kd * self.N_d * (d - y[self.xd])
        else:
            v = p.Kp * (self.r - y[_B]) + p.Ki * y[_Z] - p.Kd * y[_W]
        if self.has_P:
            v = v - p.K_s * y[_P0 + self.fb_state]
        return v

    def v_bounds(self, y) -> tuple[Any, Any]:
        """(lo, hi) of the applied voltage: the bus, narrowed by the current limit."""
        lo, hi = -self.vlim, self.vlim
        if self.current_limited:
            back, ri = self.p.K_BEMF * y[_W], self.p.R_M * self.ilim
            hi = np.minimum(hi, back + ri)
            lo = np.minimum(np.maximum(lo, back - ri), hi)
        return lo, hi

    def v_m(self, y) -> Any:
        v = self.v_cmd(y)
        if not self.limited:
            return v
        lo, hi = self.v_bounds(y)
        return np.minimum(np.maximum(v, lo), hi)

    def net_torque(self, y) -> float:
        return self.p.K_T * y[_I] - y[_TD]

    # ---------------------------------------------------------------- right-hand side
    def rhs(self, s: int) -> Callable[[float, np.ndarray], np.ndarray]:
        p = self.p
        R, L, Kb, KT, J = p.R_M, p.L_M, p.K_BEMF, p.K_T, p.J_A
        KV, TC, TDL, sigma, nD = p.K_V, p.T_C, p.T_DL, p.sigma, p.n_D
        Kp, Ki, Kd, Ks = p.Kp, p.Ki, p.Kd, p.K_s
        r, vlim, limited, aw = self.r, self.vlim, self.limited, self.aw
        ilim, current_limited = self.ilim, self.current_limited
        has_P, fb, fb_param = self.has_P, self.fb_state, self.fb_param
        filtered, N_d, on_error, xd = self.filtered, self.N_d, self.on_error, self.xd
        sf = float(s)
        slipping = s != 0
        # Dahl function at a = 1 - (T_D/T_DL)*s; while stuck s = 0 gives a = 1
        nD_is_2 = nD == 2.0

        def dahl(a: float) -> tuple[float, float]:
            aa = abs(a)
            if nD_is_2:
                return a * aa, 2.0 * aa
            return math.copysign(aa ** nD, a), nD * aa ** (nD - 1.0)

        def f(t: float, y: np.ndarray) -> np.ndarray:
            v = y.tolist()
            I, b, w, TD, z = v[0], v[1], v[2], v[3], v[4]
            e = r - b
            if filtered:
                dd = N_d * ((e if on_error else -b) - v[xd])  # dx_D/dt, and D = Kd*dx_D/dt
                vc = Kp * e + Ki * z + Kd * dd
            else:
                dd = 0.0
                vc = Kp * e + Ki * z - Kd * w
            if has_P:
                vc -= Ks * v[5 + fb]
            if limited:
                hi, lo = vlim, -vlim
                if current_limited:
                    hi = min(hi, Kb * w + R * ilim)
                    lo = min(max(lo, Kb * w - R * ilim), hi)
                V = hi if vc > hi else (lo if vc < lo else vc)
                dz = e + (V - vc) * aw
            else:
                V = vc
                dz = e
            dI = (V - Kb * w - R * I) / L
            if slipping:
                a = 1.0 - (TD / TDL) * sf
                Da, dDa = dahl(a)
                db = w
                dw = (KT * I - KV * w - TC * sf - TD) / J
                dTD = sigma * Da * w
            else:
                Da, dDa = 1.0, 0.0  # a = 1; tau2 carries s = 0 anyway
                db = dw = dTD = 0.0
            if has_P:
                PI, Pb, Pw, PT = v[5], v[6], v[7], v[8]
                tau1 = sigma * Da
                tau2 = -sigma * dDa * sf * w / TDL
                src_w = src_T = 0.0
                if fb_param == "K_V":
                    src_w = -w / J
                elif fb_param == "T_C":
                    src_w = -sf / J
                else:  # T_DL
                    src_T = -tau2 * TD / TDL
                out = [
                    dI, db, dw, dTD, dz,
                    (-R * PI - Kb * Pw) / L,
                    Pw,
                    (KT * PI - KV * Pw - PT) / J + src_w,
                    tau1 * Pw + tau2 * PT + src_T,
                ]
            else:
                out = [dI, db, dw, dTD, dz]
            if filtered:
                out.append(dd)
            out += [abs(e), e * e, V * V]
            return np.array(out)

        return f

    # ---------------------------------------------------------------- outputs
    def columns(self, ys: np.ndarray, modes: np.ndarray) -> dict[str, np.ndarray]:
        return {
            "I_M_A": ys[_I].copy(),
            "beta_rad": ys[_B].copy(),
            "beta_dot_rad_s": ys[_W].copy(),
            "T_D_inlbf": ys[_TD].copy(),
            "V_M_V": np.asarray(self.v_m(ys), dtype=float),
            "z_rad_s": ys[_Z].copy(),
            "mode": modes,
        }


def _event(fun: Callable, direction: float, tag: str) -> Callable:
    fun.terminal = True
    fun.direction = direction
    fun.tag = tag
    return fun


def _segment_events(model: _Model, s: int, sign_e: float, sat: int, div: float, armed: bool) -> list[Callable]:
    p = model.p
    KT, T_eff, r, vlim = p.K_T, model.T_eff, model.r, model.vlim
    evs: list[Callable] = []
    if s != 0:
        evs.append(_event(lambda t, y: y[_W], -float(s), "w0"))
        band = model.band
        if band > 0.0:  # armed above the band: the rate falling into it; else rising out of it
            evs.append(_event(lambda t, y: s * y[_W] - band, -1.0, "band") if armed
                       else _event(lambda t, y: s * y[_W] - band, 1.0, "rearm"))
        if s == sign_e:  # moving towards the target: beta = r can be crossed (at most once)
            evs.append(_event(lambda t, y: y[_B] - r, float(s), "ecross"))
        evs.append(_event(lambda t, y: y[_B] - div, 1.0, "diverged"))
        evs.append(_event(lambda t, y: -y[_B] - div, 1.0, "diverged"))
    else:
        evs.append(_event(lambda t, y: KT * y[_I] - y[_TD] - T_eff, 1.0, "break+"))
        evs.append(_event(lambda t, y: -(KT * y[_I] - y[_TD]) - T_eff, 1.0, "break-"))
    if model.limited:
        vc, bounds = model.v_cmd, model.v_bounds
        if sat == 0:
            evs.append(_event(lambda t, y: vc(y) - bounds(y)[1], 1.0, "sat+"))
            evs.append(_event(lambda t, y: bounds(y)[0] - vc(y), 1.0, "sat-"))
        elif sat > 0:
            evs.append(_event(lambda t, y: vc(y) - bounds(y)[1], -1.0, "unsat"))
        else:
            evs.append(_event(lambda t, y: bounds(y)[0] - vc(y), -1.0, "unsat"))
        # the bound's handover between the bus and the current limit (|K_BEMF*beta_dot| =
        # v_limit_V - R_M*i_limit_A, a kink of the bound) is not an event: the solver's own
        # error control steps through it
    return evs


def _evaluate_segments(segments: list[_Segment], t: np.ndarray, n_state: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense solution on sorted times ``t``; a point on a boundary takes the later segment."""
    ys = np.full((n_state, t.size), np.nan)
    modes = np.full(t.size, np.nan)
    live = [g for g in segments if g.t1 > g.t0]
    for k, g in enumerate(live):
        lo = int(np.searchsorted(t, g.t0, side="left"))
        hi = int(np.searchsorted(t, g.t1, side="right"))
        if k == len(live) - 1:  # rounding of the grid's last point past t_end
            hi = int(np.searchsorted(t, g.t1 + 1e-9 * max(1.0, abs(g.t1)), side="right"))
        if hi > lo:
            ys[:, lo:hi] = g(t[lo:hi])
            modes[lo:hi] = g.s
    return ys, modes


def reference_run(
    params: Parameters,
    options: SimOptions,
    *,
    t_out: np.ndarray | None = None,
    method: str = "Radau",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_step: float = 0.05,
) -> ReferenceResult:
    """Integrate the model of docs/MODEL.md with ``solve_ivp`` and located events.

    ``atol`` is relative to each state's typical size (current ~ step*Kp/R_M, angle and
    rate ~ step, Dahl torque ~ T_DL, filter ~ step/J_A, ...), so the default 1e-12 means
    1e-12 of that size. ``max_step`` bounds the solver step so that no ``beta_dot`` sign
    change is stepped over. ``t_out`` (sorted, within [0, t_end_s]) defaults to
    ``np.arange(0, t_end_s + dt_s/2, dt_s)``.
    """
    wall0 = time.perf_counter()
    model = _Model(params, options)
    t_end = float(options.t_end_s)
    if t_out is None:
        t_out = np.arange(0.0, t_end + options.dt_s / 2, options.dt_s)
    t_out = np.asarray(t_out, dtype=float)
    if t_out.ndim != 1 or t_out.size == 0:
        raise ValueError("t_out must be a non-empty 1-D array")
    if np.any(np.diff(t_out) < 0):
        raise ValueError("t_out must be sorted ascending")
    if t_out[0] < 0 or t_out[-1] > t_end * (1 + 1e-9) + 1e-12:
        raise ValueError(f"t_out must lie in [0, t_end_s={t_end}]")

    atol_vec = float(atol) * model.scale()
    p = params
    r = model.r
    T_eff = model.T_eff
    div = float(options.divergence_rad)

    y = model.initial_state()
    t = 0.0
    s = 0  # stuck at rest
    armed = False  # the velocity band's stick test: armed once slipping faster than the band
    sign_e = _sgn(r)
    vc0 = model.v_cmd(y)
    lo0, hi0 = model.v_bounds(y)
    sat = 0 if (not model.limited or lo0 < vc0 < hi0) else int(_sgn(vc0))
    segments: list[_Segment] = []
    events: list[tuple[float, str]] = []
    status = ""
    nfev = njev = nlu = 0
    spurious = 0
    stalls = 0  # consecutive zero-length segments (guard against a loop at one instant)

    def breakaway_now(yv: np.ndarray) -> int:
        """Direction of an immediate breakaway from the stuck state ``yv``, or 0."""
        N = model.net_torque(yv)
        if abs(N) > T_eff:
            return int(_sgn(N))
        if abs(N) == T_eff:
            dN = p.K_T * model.rhs(0)(t, yv)[_I]  # T_D is frozen while stuck
            if N != 0 and N * dN > 0:
                return int(_sgn(N))
            if N == 0 and dN != 0:  # T_eff = 0
                return int(_sgn(dN))
        return 0

    while True:
        if t >= t_end - 1e-12 * max(1.0, t_end):
            break
        if s == 0:
            d = breakaway_now(y)
            if d != 0:
                s = d
                y[_W] = 0.0
                events.append((t, "breakaway"))
                if len(events) >= options.max_events:
                    status = "event_limit"
                    break
                continue
        evs = _segment_events(model, s, sign_e, sat, div, armed)
        res = solve_ivp(model.rhs(s), (t, t_end), y, method=method, rtol=rtol, atol=atol_vec,
                        max_step=max_step, dense_output=True, events=evs)
        nfev += int(res.nfev)
        njev += int(res.njev)
        nlu += int(res.nlu)
        if res.status < 0 or res.y.shape[1] == 0:
            status = "nonfinite"
            break
        t1 = float(res.t[-1])
        y1 = res.y[:, -1].copy()
        if s == 0:
            y1[_FROZEN] = y[_FROZEN]
        if not np.all(np.isfinite(y1)):
            status = "nonfinite"
            break
        segments.append(_Segment(t, t1, s, res.sol if t1 > t else None, y.copy(), y1.copy()))
        stalls = stalls + 1 if t1 <= t else 0
        if stalls > 50:
            status = "nonfinite"
            break
        t, y = t1, y1
        if res.status == 0:
            break
        fired = [ev.tag for ev, te in zip(evs, res.t_events) if te.size and te[-1] == t1]
        if "diverged" in fired:
            status = "diverged"
            break
        if "w0" in fired:
            y[_W] = 0.0
            armed = False
            N = model.net_torque(y)
            if abs(N) <= T_eff:
                s = 0
                events.append((t, "stick"))
            elif _sgn(N) != s:
                s = int(_sgn(N))
                events.append((t, "reverse"))
            else:  # spurious: the rate cannot leave the sign s with N pushing along s;
                spurious += 1  # continue slipping in the same direction from beta_dot = 0
        if "rearm" in fired:
            armed = True
        if "band" in fired and s != 0:
            armed = False  # held: stuck; not held: slip on towards beta_dot = 0
            if abs(model.net_torque(y)) <= T_eff:
                y[_W] = 0.0
                s = 0
                events.append((t, "stick"))
        if "break+" in fired or "break-" in fired:
            N = model.net_torque(y)
            s = int(_sgn(N)) if N != 0 else (1 if "break+" in fired else -1)
            y[_W] = 0.0
            armed = False
            events.append((t, "breakaway"))
        if "ecross" in fired:
            sign_e = -sign_e
        if "sat+" in fired:
            sat = 1
        elif "sat-" in fired:
            sat = -1
        elif "unsat" in fired:
            sat = 0
        if len(events) >= options.max_events:
            status = "event_limit"
            break

    t_stop = t
    reached_end = status == ""

    # ------------------------------------------------------------ outputs on t_out
    ys, modes = _evaluate_segments(segments, t_out, model.n_state)
    if not reached_end:
        ys[:, t_out > t_stop] = np.nan
        modes[t_out > t_stop] = np.nan
    states = model.columns(ys, modes)

    metrics = _metrics(model, segments, t_out, y, t_stop, reached_end, events)
    if reached_end:
        err = abs(metrics["steady_state_error_rad"])
        if not math.isfinite(err):
            status = "nonfinite"
        elif err > 0.05 * abs(r):
            status = "unsettled"
        elif err > 0.02 * abs(r):
            status = "unsettled_2pct"
        else:
            status = "ok"
    info = {
        "method": method, "rtol": rtol, "atol": atol, "max_step": max_step,
        "nfev": nfev, "njev": njev, "nlu": nlu, "n_segments": len(segments), "spurious_rate_zeros": spurious,
        "t_stop_s": t_stop, "wall_s": time.perf_counter() - wall0,
    }
    return ReferenceResult(t_s=t_out, states=states, events=events, metrics=metrics, status=status,
                           info=info, _segments=segments, _model=model)


# ---------------------------------------------------------------------------- metrics

def _metrics(model: _Model, segments: list[_Segment], t_out: np.ndarray, y_end: np.ndarray,
             t_stop: float, reached_end: bool, events: list[tuple[float, str]]) -> dict[str, float]:
    nan = float("nan")
    r = model.r
    live = [g for g in segments if g.t1 > g.t0]
    m: dict[str, float] = {k: nan for k in REFERENCE_METRIC_NAMES}

    def yn(g: _Segment, tt: float) -> float:  # normalised angle beta/r on segment g
        return float(g(tt)[_B]) / r

    # --- peak: beta is monotone inside each segment, so its max is at a boundary
    best, best_t = 0.0, 0.0  # y(0) = 0
    for g in live:
        for tt, yy in ((g.t0, g.y0), (g.t1, g.y1)):
            v = yy[_B] / r
            if v > best:
                best, best_t = v, tt
    m["overshoot_pct"] = 100.0 * (best - 1.0) if best > 1.0 else 0.0
    m["peak_time_s"] = best_t

    # --- rise: first crossings of 10% and 90% (monotone per segment: one root at most)
    def first_crossing(level: float) -> float:
        for g in live:
            a, b = g.y0[_B] / r, g.y1[_B] / r
            if a < level <= b:
                if b == level:
                    return g.t1
                return brentq(lambda tt: yn(g, tt) - level, g.t0, g.t1, xtol=1e-14, rtol=1e-15, maxiter=200)
        return nan

    t10, t90 = first_crossing(0.1), first_crossing(0.9)
    m["rise_time_s"] = t90 - t10 if (math.isfinite(t10) and math.isfinite(t90)) else nan

    # --- settling: last instant |e| is outside the band (NaN if outside at t_end)
    def settling(tol: float) -> float:
        if not reached_end or not live:
            return nan
        if abs(1.0 - y_end[_B] / r) > tol:
            return nan
        for g in reversed(live):
            a, b = g.y0[_B] / r, g.y1[_B] / r
            out_a, out_b = abs(1.0 - a) > tol, abs(1.0 - b) > tol
            if out_b:
                return g.t1
            if out_a:
                level = 1.0 - tol if a < 1.0 - tol else 1.0 + tol
                return brentq(lambda tt: yn(g, tt) - level, g.t0, g.t1, xtol=1e-14, rtol=1e-15, maxiter=200)
        return 0.0

    m["settling_time_2pct_s"] = settling(0.02)
    m["settling_time_5pct_s"] = settling(0.05)

    # --- end values and integrals (quadrature states)
    if reached_end:
        m["steady_state_error_rad"] = r - float(y_end[_B])
        m["iae"] = float(y_end[model.q_iae])
        m["ise"] = float(y_end[model.q_ise])
        m["control_energy_V2s"] = float(y_end[model.q_en])
        m["quadratic_cost"] = model.o.q_weight * m["ise"] + model.o.r_weight * m["control_energy_V2s"]

    # --- peaks of |V_M| and |I_M| on the dense solution
    m["peak_voltage_V"] = _dense_abs_max(live, t_out, t_stop, lambda Y: model.v_m(Y))
    m["peak_current_A"] = _dense_abs_max(live, t_out, t_stop, lambda Y: Y[_I])

    # --- stick-slip counters
    m["stick_count"] = float(sum(1 for _, k in events if k == "stick"))
    t_first = next((tt for tt, k in events if k == "breakaway"), None)
    stuck = 0.0
    if t_first is not None:
        for g in live:
            if g.s == 0 and g.t0 >= t_first:
                stuck += g.t1 - g.t0
    m["time_stuck_s"] = stuck
    return m


def _dense_abs_max(live: list[_Segment], t_out: np.ndarray, t_stop: float, fun: Callable) -> float:
    """max |fun(y(t))| over the dense solution, sampled at solver steps and t_out, refined."""
    best, where = -1.0, None
    for k, g in enumerate(live):
        ts = np.asarray(g.sol.ts, dtype=float) if g.sol is not None else np.array([g.t0, g.t1])
        extra = t_out[(t_out >= g.t0) & (t_out <= g.t1)]
        ts = np.unique(np.concatenate([ts, extra, [g.t0, g.t1]]))
        ts = ts[(ts >= g.t0) & (ts <= g.t1)]
        vals = np.abs(np.asarray(fun(g(ts)), dtype=float))
        if vals.size == 0 or not np.any(np.isfinite(vals)):
            continue
        j = int(np.nanargmax(vals))
        if vals[j] > best:
            best, where = float(vals[j]), (k, ts, j)
    if where is None:
        return float("nan")
    k, ts, j = where
    g = live[k]
    lo, hi = ts[max(j - 1, 0)], ts[min(j + 1, ts.size - 1)]
    if hi > lo:
        res = minimize_scalar(lambda tt: -abs(float(fun(g(tt)))), bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-12 * max(1.0, hi)})
        if res.success and -res.fun > best:
            best = float(-res.fun)
    return best
