"""Plant and controller parameters (the paper's symbols), simulation options, presets.

Every value a run depends on lives either in :class:`Parameters` (may differ per
sample: friction, motor, inertia, gains) or in :class:`SimOptions` (one per batch:
horizon, step, controller structure, metric weights). Validation happens here, at
the Python boundary, and names the offending field; the kernels never raise.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from typing import Any, Iterable, Mapping

import numpy as np


class ParameterError(ValueError):
    """A parameter or option is missing, unknown or out of its allowed range.

    ``field`` names the offending parameter, ``allowed`` states the range.
    """

    def __init__(self, field: str, message: str, allowed: str = ""):
        self.field = field
        self.allowed = allowed
        super().__init__(f"{field}: {message}" + (f" (allowed: {allowed})" if allowed else ""))


@dataclass(frozen=True)
class ParameterSpec:
    symbol: str
    unit: str
    lower: float  # bound on the value
    strict: bool  # True: value > lower; False: value >= lower
    description: str

    @property
    def allowed(self) -> str:
        return f"{'>' if self.strict else '>='} {self.lower:g} {self.unit}".rstrip()


#: Every parameter, in kernel column order. Units are the paper's.
PARAMETER_SPECS: tuple[ParameterSpec, ...] = (
    ParameterSpec("K_V", "in-lbf-s/rad", 0.0, False, "viscous friction coefficient"),
    ParameterSpec("T_C", "in-lbf", 0.0, False, "Coulomb friction torque"),
    ParameterSpec("T_DL", "in-lbf", 0.0, True, "Dahl friction limit"),
    ParameterSpec("T_S", "in-lbf", 0.0, False, "static (breakaway) friction torque"),
    ParameterSpec("sigma", "in-lbf/rad", 0.0, True, "slope of the Dahl friction model"),
    ParameterSpec("R_M", "ohm", 0.0, True, "motor resistance"),
    ParameterSpec("L_M", "H", 0.0, True, "motor inductance"),
    ParameterSpec("K_BEMF", "V-s/rad", 0.0, False, "motor back-EMF constant"),
    ParameterSpec("K_T", "in-lbf/A", 0.0, True, "motor current-to-torque constant"),
    ParameterSpec("J_A", "in-lbf-s^2", 0.0, True, "array axis moment of inertia"),
    ParameterSpec("Kp", "V/rad", 0.0, False, "PID proportional gain"),
    ParameterSpec("Ki", "V/(rad-s)", 0.0, False, "PID integral gain"),
    ParameterSpec("Kd", "V-s/rad", 0.0, False, "PID derivative gain"),
    ParameterSpec("K_s", "V-in-lbf-s^2/rad", -math.inf, True, "sensitivity-feedback gain (0: the paper's W/O case)"),
    ParameterSpec("n_D", "", 1.0, False, "Dahl exponent (the paper prints 2)"),
)
PARAMETER_NAMES: tuple[str, ...] = tuple(s.symbol for s in PARAMETER_SPECS)
SPEC_BY_NAME: dict[str, ParameterSpec] = {s.symbol: s for s in PARAMETER_SPECS}
#: The friction parameters the paper disperses.
FRICTION_NAMES: tuple[str, ...] = ("K_V", "T_C", "T_DL", "T_S", "sigma")
#: The uncertain parameters of the paper's sensitivity model, alpha = [K_V, T_C, T_DL].
SENSITIVITY_PARAMS: tuple[str, ...] = ("K_V", "T_C", "T_DL")
#: The plant state X = [I_M, beta, beta_dot, T_D], names as used in column names.
STATE_NAMES: tuple[str, ...] = ("I_M", "beta", "beta_dot", "T_D")


def _check_value(spec: ParameterSpec, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(spec.symbol, f"not a number: {value!r}", spec.allowed) from None
    if not math.isfinite(v):
        raise ParameterError(spec.symbol, f"must be finite, got {v}", spec.allowed)
    if (v <= spec.lower) if spec.strict else (v < spec.lower):
        raise ParameterError(spec.symbol, f"out of range: {v:g}", spec.allowed)
    return v


@dataclass(frozen=True)
class Parameters:
    """One parameter set, in the paper's symbols and units (see PARAMETER_SPECS)."""

    K_V: float
    T_C: float
    T_DL: float
    T_S: float
    sigma: float
    R_M: float
    L_M: float
    K_BEMF: float
    K_T: float
    J_A: float
    Kp: float
    Ki: float
    Kd: float
    K_s: float
    n_D: float = 2.0

    def __post_init__(self) -> None:
        for spec in PARAMETER_SPECS:
            object.__setattr__(self, spec.symbol, _check_value(spec, getattr(self, spec.symbol)))

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], base: "Parameters | None" = None) -> "Parameters":
        """Build from a mapping of symbols; missing symbols come from ``base``.

        K_BEMF follows K_T (energy consistency, :func:`consistent_K_BEMF`) when it is not
        given and either there is no base or the base is consistent; a preset's
        ``K_BEMF_free`` flag is accepted and dropped (:func:`preset_parameters` checks it).
        """
        values = {k: v for k, v in values.items() if k != K_BEMF_FREE}
        check_names(values.keys())
        merged = dataclasses.asdict(base) if base is not None else {}
        merged.update(_with_consistent_K_BEMF(values, base))
        missing = [n for n in PARAMETER_NAMES if n not in merged and n != "n_D"]
        if missing:
            raise ParameterError(missing[0], "missing")
        return cls(**merged)

    def replace(self, **changes: Any) -> "Parameters":
        """A copy with ``changes``; a consistent motor keeps K_BEMF = 0.112985*K_T when only K_T changes."""
        check_names(changes.keys())
        return dataclasses.replace(self, **_with_consistent_K_BEMF(changes, self))

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @property
    def K_BEMF_ratio(self) -> float:
        """K_BEMF / (0.112985*K_T): 1 for an energy-consistent motor (see :func:`energy_consistency`)."""
        return self.K_BEMF / consistent_K_BEMF(self.K_T)

    @property
    def energy_consistent(self) -> bool:
        """True when the motor converts power without loss or gain: K_BEMF = 0.112985*K_T."""
        return is_energy_consistent(self.K_BEMF, self.K_T)


def check_names(names: Iterable[str]) -> None:
    for name in names:
        if name not in SPEC_BY_NAME:
            raise ParameterError(str(name), "unknown parameter", "one of " + ", ".join(PARAMETER_NAMES))


def parameter_table(samples: Any, base: Parameters) -> np.ndarray:
    """Validated (n_samples, n_params) float64 array in PARAMETER_NAMES column order.

    ``samples`` is a DataFrame or a mapping of equal-length arrays keyed by symbol; a
    missing symbol takes ``base``'s value. The error names the column and first bad row.
    """
    if hasattr(samples, "columns"):
        columns = {str(c): samples[c].to_numpy() for c in samples.columns}
    else:
        columns = {str(k): np.atleast_1d(np.asarray(v)) for k, v in dict(samples).items()}
    check_names(columns)
    if "K_T" in columns and "K_BEMF" not in columns and base.energy_consistent:
        # a consistent motor stays consistent when K_T is dispersed (engineering the same motor)
        columns["K_BEMF"] = consistent_K_BEMF(np.asarray(columns["K_T"], dtype=np.float64))
    lengths = {len(v) for v in columns.values()}
    if len(lengths) > 1:
        raise ParameterError("samples", f"columns have different lengths {sorted(lengths)}")
    n = lengths.pop() if lengths else 1
    table = np.empty((n, len(PARAMETER_NAMES)), dtype=np.float64)
    for j, spec in enumerate(PARAMETER_SPECS):
        if spec.symbol not in columns:
            table[:, j] = getattr(base, spec.symbol)
            continue
        try:
            col = np.asarray(columns[spec.symbol], dtype=np.float64)
        except (TypeError, ValueError):
            raise ParameterError(spec.symbol, "column is not numeric", spec.allowed) from None
        bad = ~np.isfinite(col) | ((col <= spec.lower) if spec.strict else (col < spec.lower))
        if bad.any():
            i = int(np.argmax(bad))
            raise ParameterError(spec.symbol, f"row {i}: out of range: {col[i]:g}", spec.allowed)
        table[:, j] = col
    return table


# --------------------------------------------------------------------------- preset files

#: The shipped presets (docs/CALIBRATION.md): ``paper-fit``, the effective constants fitted
#: to the paper's tables (a motor that is not energy-consistent, an ideal derivative); and
#: ``ssf``, a physical plant (energy-consistent motor, 120-160 V bus, current limit,
#: filtered derivative, an inertia derived from the array's size).
PRESETS = ("paper-fit", "ssf")
#: Other names a shipped preset answers to: ``paper`` was paper-fit's name before ssf existed.
PRESET_ALIASES = {"paper": "paper-fit"}
#: The preset every command uses unless told otherwise (the choice and its evidence:
#: docs/CALIBRATION.md, "Which preset is the default").
DEFAULT_PRESET = "paper-fit"


PRESET_ALLOWED = ", ".join(PRESETS + tuple(PRESET_ALIASES)) + ", or the path of a preset .toml file"


def is_shipped_preset(name: str) -> bool:
    return str(name) in PRESETS or str(name) in PRESET_ALIASES


def canonical_preset(name: str) -> str:
    """A shipped preset's own name (``paper`` -> ``paper-fit``); other names unchanged."""
    return PRESET_ALIASES.get(str(name), str(name))


def is_preset_file(name: str) -> bool:
    """True when ``name`` names a preset file (a path ending in .toml), not a shipped preset."""
    return str(name).endswith(".toml") and not is_shipped_preset(name)


def preset_document(name: str) -> dict[str, Any]:
    """The preset's TOML document (parameters and provenance): a shipped preset from
    package data, or a preset file such as ``gimbal-mc calibrate --out FILE`` writes."""
    if is_preset_file(name):
        try:
            with open(name, "rb") as f:
                doc = tomllib.load(f)
        except OSError as exc:
            raise ParameterError("preset", f"cannot read {name}: {exc.strerror}", PRESET_ALLOWED) from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ParameterError("preset", f"{name} is not valid TOML: {exc}", PRESET_ALLOWED) from None
        if not isinstance(doc.get("parameters"), dict):
            raise ParameterError("preset", f"{name} has no [parameters] table", PRESET_ALLOWED)
        return doc
    if not is_shipped_preset(name):
        raise ParameterError("preset", f"unknown preset {name!r}", PRESET_ALLOWED)
    text = resources.files("gimbal_mc.engine.presets").joinpath(f"{canonical_preset(name)}.toml").read_text()
    return tomllib.loads(text)


def shipped_preset_dir():
    """The folder of the shipped presets (a file there is never overwritten by calibrate)."""
    return resources.files("gimbal_mc.engine.presets")


# --------------------------------------------------------------------------- options

DERIVATIVE_MODES = ("rate", "error")
PLANT_STATES_FOR_FEEDBACK = STATE_NAMES


def model_options(doc: Mapping[str, Any]) -> dict[str, Any]:
    """The model choices of a preset document's ``[options]`` table (derivative
    placement, voltage limit, velocity band), as SimOptions keyword arguments; a choice
    the table leaves out is the exact model's (EXACT_MODEL_OPTIONS)."""
    o = doc.get("options", {})
    return {"derivative": str(o.get("derivative", "rate")),
            "v_limit_V": float(o.get("v_limit_V", math.inf)),  # TOML has no inf literal: stored as "inf"
            "i_limit_A": float(o.get("i_limit_A", math.inf)),
            "derivative_filter_N": float(o.get("derivative_filter_N", math.inf)),
            "anti_windup_time_s": float(o.get("anti_windup_time_s", 1.0)),
            "stick_band_rad_s": float(o.get("stick_band_rad_s", 0.0))}


def calibrated_model_options() -> dict[str, Any]:
    """The default preset's model choices, written by ``gimbal-mc calibrate``. They are
    SimOptions' defaults, so every command runs the calibrated model unless told otherwise;
    a command on another preset takes that preset's (:func:`preset_options`)."""
    return model_options(preset_document(DEFAULT_PRESET))


def preset_options(name: str) -> dict[str, Any]:
    """The SimOptions keyword arguments of a preset's ``[options]`` (a shipped name or a file)."""
    return model_options(preset_document(name))


_CALIBRATED = calibrated_model_options()

#: the slipping steps' default local error tolerances (SimOptions.rtol, atol), chosen to meet
#: the accuracy bar of docs/MODEL.md ("Accuracy") at the least cost
DEFAULT_RTOL = 1e-4
DEFAULT_ATOL = 1e-9
#: the model with none of the calibrated choices: derivative on rate, no voltage limit, the
#: exact Karnopp stick-slip (zero-width band); pass as ``**EXACT_MODEL_OPTIONS``
EXACT_MODEL_OPTIONS: dict[str, Any] = {"derivative": "rate", "v_limit_V": math.inf, "i_limit_A": math.inf,
                                       "derivative_filter_N": math.inf, "anti_windup_time_s": 1.0,
                                       "stick_band_rad_s": 0.0}


@dataclass(frozen=True)
class SimOptions:
    """Options shared by every sample of a batch.

    Control law (sign convention): the command is
    ``V_cmd = Kp*e + Ki*z - Kd*beta_dot - K_s*S`` with ``e = step_rad - beta``,
    ``z = integral of e`` and ``S`` the plant-form sensitivity state chosen by
    ``feedback_state``/``feedback_param`` (default d(beta_dot)/dK_V). The minus on
    ``K_s*S`` is the state-feedback convention u = -K x; after a positive move
    S is negative (about -move/J_A), so a positive K_s adds a positive, slowly
    fading bias that helps the integrator through Coulomb friction.

    ``derivative``, ``v_limit_V``, ``i_limit_A``, ``derivative_filter_N`` and
    ``stick_band_rad_s`` default to the default preset's choices
    (:func:`calibrated_model_options`).
    """

    t_end_s: float = 150.0
    dt_s: float = 0.05
    step_rad: float = 1.0
    derivative: str = _CALIBRATED["derivative"]  # "rate": -Kd*beta_dot; "error": Kd*de/dt (an impulse at t=0)
    v_limit_V: float = _CALIBRATED["v_limit_V"]  # voltage limit; inf = none (the paper states none)
    # the drive's current limit, A; inf = none. Modelled as a clamp of the applied voltage to
    # K_BEMF*beta_dot +- R_M*i_limit_A, the voltage that holds the current at the limit, so
    # |I_M| <= i_limit_A is invariant (dI_M/dt <= R_M*(i_limit_A - I_M)/L_M); docs/MODEL.md
    i_limit_A: float = _CALIBRATED["i_limit_A"]
    anti_windup_time_s: float = _CALIBRATED["anti_windup_time_s"]  # back-calculation tracking time, s (only when limited)
    feedback_param: str = "K_V"
    feedback_state: str = "beta_dot"
    plant_sensitivities: tuple[str, ...] = ()  # extra plant-form filters to run (columns on request)
    q_weight: float = 1.0  # quadratic_cost = integral of q*e^2 + r*V^2
    r_weight: float = 1e-8
    max_events: int = 20000  # per sample; past it the sample stops with status "event_limit"
    divergence_rad: float = 1e3  # |beta| beyond this: status "diverged"
    # Karnopp velocity band, rad/s: a slipping rate that falls into |beta_dot| <= band while
    # |K_T*I_M - T_D| <= T_S_eff sticks there (beta_dot -> 0); 0 = the exact model (docs/MODEL.md)
    stick_band_rad_s: float = _CALIBRATED["stick_band_rad_s"]
    # derivative filter, 1/s: the derivative term is Kd*s/(1 + s/N) on the error or on the
    # measured angle (``derivative``); tau_d = 1/N. inf (default) = the ideal derivative,
    # the paper's PID as printed (docs/MODEL.md)
    derivative_filter_N: float = _CALIBRATED["derivative_filter_N"]
    # local error tolerances of the slipping steps (dt_s is then the largest step): a step
    # whose embedded error estimate exceeds atol + rtol*|y| per state is retaken smaller
    # (docs/MODEL.md, "Numerics"); rtol = inf takes every step at dt_s. Stuck intervals are
    # exact whatever these are.
    rtol: float = DEFAULT_RTOL
    atol: float = DEFAULT_ATOL
    # leap over stuck grid steps, 2^q at a time, where no grid point inside can switch
    # (engine/stuck_leaps.py); False takes them one by one (the same results to round-off)
    stuck_leaps: bool = True
    # take two slipping grid steps as one step of 2 dt_s where its error estimate is at most
    # 1/32 of the tolerance (engine.integrate.DOUBLE_ERR_MAX); False takes every slipping
    # grid step (results differ at the tolerance's level: docs/MODEL.md, "Double grid steps")
    double_steps: bool = True

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(name, f"must be a finite number > 0, got {v!r}", "> 0")

        for name in ("t_end_s", "dt_s", "anti_windup_time_s", "divergence_rad"):
            positive(name)
        if not (isinstance(self.v_limit_V, (int, float)) and self.v_limit_V > 0):
            raise ParameterError("v_limit_V", f"must be > 0 (inf for none), got {self.v_limit_V!r}", "> 0")
        if not (isinstance(self.i_limit_A, (int, float)) and self.i_limit_A > 0):
            raise ParameterError("i_limit_A", f"must be > 0 (inf for none), got {self.i_limit_A!r}",
                                 "> 0 A, or inf for none")
        if not (isinstance(self.step_rad, (int, float)) and math.isfinite(self.step_rad) and self.step_rad != 0):
            raise ParameterError("step_rad", f"must be finite and nonzero, got {self.step_rad!r}", "!= 0")
        if self.dt_s > self.t_end_s:
            raise ParameterError("dt_s", f"{self.dt_s} exceeds t_end_s={self.t_end_s}", f"<= {self.t_end_s}")
        if self.t_end_s / self.dt_s > 1e8:
            raise ParameterError("dt_s", "more than 1e8 steps", f">= {self.t_end_s / 1e8:g} s")
        if self.derivative not in DERIVATIVE_MODES:
            raise ParameterError("derivative", f"got {self.derivative!r}", " or ".join(DERIVATIVE_MODES))
        if self.feedback_param not in SENSITIVITY_PARAMS:
            raise ParameterError("feedback_param", f"got {self.feedback_param!r}", ", ".join(SENSITIVITY_PARAMS))
        if self.feedback_state not in STATE_NAMES:
            raise ParameterError("feedback_state", f"got {self.feedback_state!r}", ", ".join(STATE_NAMES))
        for p in self.plant_sensitivities:
            if p not in SENSITIVITY_PARAMS:
                raise ParameterError("plant_sensitivities", f"got {p!r}", ", ".join(SENSITIVITY_PARAMS))
        for name in ("q_weight", "r_weight", "stick_band_rad_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(name, f"must be finite and >= 0, got {v!r}", ">= 0")
        if not (isinstance(self.derivative_filter_N, (int, float)) and self.derivative_filter_N > 0
                and not math.isnan(self.derivative_filter_N)):
            raise ParameterError("derivative_filter_N", f"must be > 0 (inf for none), got {self.derivative_filter_N!r}",
                                 "> 0 1/s, or inf for the ideal derivative")
        if not (isinstance(self.rtol, (int, float)) and self.rtol >= 1e-12 and not math.isnan(self.rtol)):
            raise ParameterError("rtol", f"must be >= 1e-12 (inf: fixed steps of dt_s), got {self.rtol!r}",
                                 ">= 1e-12, or inf for fixed steps")
        if not (isinstance(self.atol, (int, float)) and math.isfinite(self.atol) and self.atol > 0):
            raise ParameterError("atol", f"must be a finite number > 0, got {self.atol!r}", "> 0")
        for name in ("stuck_leaps", "double_steps"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(name, f"must be true or false, got {getattr(self, name)!r}", "true or false")
        if not (isinstance(self.max_events, int) and self.max_events >= 1):
            raise ParameterError("max_events", f"got {self.max_events!r}", "integer >= 1")

    @property
    def n_steps(self) -> int:
        return int(math.ceil(self.t_end_s / self.dt_s - 1e-9))

    def filters(self) -> tuple[str, ...]:
        """Plant-form filters to run, feedback filter first, in SENSITIVITY_PARAMS order."""
        wanted = set(self.plant_sensitivities) | {self.feedback_param}
        return tuple(p for p in SENSITIVITY_PARAMS if p in wanted)


OPTION_NAMES = tuple(f.name for f in dataclasses.fields(SimOptions))


def make_options(**options: Any) -> SimOptions:
    for name in options:
        if name not in OPTION_NAMES:
            raise ParameterError(name, "unknown option", "one of " + ", ".join(OPTION_NAMES))
    if "plant_sensitivities" in options:
        options["plant_sensitivities"] = tuple(options["plant_sensitivities"])
    return SimOptions(**options)


# --------------------------------------------------------------------------- presets

def load_preset(name: str = DEFAULT_PRESET) -> Parameters:
    return preset_parameters(preset_document(name))


# --------------------------------------------------------------------------- motor energy consistency
#
# A DC motor converts electrical power K_BEMF*beta_dot*I_M into mechanical power
# K_T*I_M*beta_dot without loss or gain only if its torque constant in N·m/A equals its
# back-EMF constant in V·s/rad. In the paper's units (in-lbf) that is
# K_BEMF [V·s/rad] = 0.112985 * K_T [in-lbf/A] (1 in-lbf = 0.112985 N·m). A gear train
# scales both constants alike, so it cannot change the ratio. A preset therefore states
# K_BEMF only when it frees it (``K_BEMF_free = true`` in its [parameters], with the
# value); otherwise K_BEMF is derived from K_T. A freed, inconsistent value is allowed
# (the paper-fit's effective damping), and every result using it says so through
# :func:`energy_consistency`.

#: V·s/rad of back-EMF per in-lbf/A of torque constant: 1 in-lbf = 0.112985 N·m
K_BEMF_PER_K_T = 0.112985
#: relative tolerance of the consistency test (what a value written with fewer digits keeps)
ENERGY_CONSISTENCY_RTOL = 1e-6
#: the preset key that frees K_BEMF from K_T
K_BEMF_FREE = "K_BEMF_free"


def consistent_K_BEMF(K_T: Any) -> Any:
    """The energy-consistent back-EMF constant, V·s/rad, of a torque constant K_T in in-lbf/A
    (a float or an array)."""
    return K_BEMF_PER_K_T * K_T


def is_energy_consistent(K_BEMF: float, K_T: float) -> bool:
    return bool(abs(K_BEMF - consistent_K_BEMF(K_T)) <= ENERGY_CONSISTENCY_RTOL * consistent_K_BEMF(K_T))


def energy_consistency(params: "Parameters | Mapping[str, Any]") -> dict[str, Any]:
    """Whether a parameter set's motor is energy-consistent, for reports and metadata.

    ``params``: Parameters, or a mapping with ``K_BEMF`` and ``K_T`` (floats). Returns
    ``{"energy_consistent": bool, "K_BEMF_ratio": K_BEMF / (0.112985*K_T),
    "K_BEMF_V_s_rad": K_BEMF, "K_BEMF_consistent_V_s_rad": 0.112985*K_T, "note": str}``;
    the note is "" when consistent, else one line saying by how much it is not.
    """
    get = params.get if isinstance(params, Mapping) else (lambda k: getattr(params, k))
    k_bemf, k_t = float(get("K_BEMF")), float(get("K_T"))
    ok = is_energy_consistent(k_bemf, k_t)
    ratio = k_bemf / consistent_K_BEMF(k_t)
    note = "" if ok else (f"motor not energy-consistent: K_BEMF = {k_bemf:.6g} V-s/rad is {ratio:.4g} x "
                          f"0.112985*K_T = {consistent_K_BEMF(k_t):.6g} (a freed, effective value)")
    return {"energy_consistent": ok, "K_BEMF_ratio": ratio, "K_BEMF_V_s_rad": k_bemf,
            "K_BEMF_consistent_V_s_rad": consistent_K_BEMF(k_t), "note": note}


def _with_consistent_K_BEMF(values: Mapping[str, Any], base: "Parameters | None") -> dict[str, Any]:
    """``values`` plus K_BEMF = 0.112985*K_T when K_T is given, K_BEMF is not, and there is
    no base or the base's motor is consistent (a freed base keeps its K_BEMF)."""
    out = dict(values)
    if "K_T" in out and "K_BEMF" not in out and (base is None or base.energy_consistent):
        try:
            out["K_BEMF"] = consistent_K_BEMF(float(out["K_T"]))
        except (TypeError, ValueError):
            pass  # Parameters' own check names K_T
    return out


def preset_parameters(doc: Mapping[str, Any]) -> Parameters:
    """The Parameters of a preset document's [parameters], with the K_BEMF rule enforced.

    Without ``K_BEMF_free = true``, K_BEMF may be left out (it is then 0.112985*K_T) or
    given equal to it; an inconsistent K_BEMF is refused. With it, K_BEMF must be given and
    is kept as it is.
    """
    values = dict(doc["parameters"])
    free = values.pop(K_BEMF_FREE, False)
    if not isinstance(free, bool):
        raise ParameterError(K_BEMF_FREE, f"got {free!r}", "true or false")
    if free and "K_BEMF" not in values:
        raise ParameterError("K_BEMF", f"missing: {K_BEMF_FREE} = true keeps a stated K_BEMF", "a value in V-s/rad")
    if not free and "K_BEMF" in values and "K_T" in values:
        k_bemf, k_t = float(values["K_BEMF"]), float(values["K_T"])
        if not is_energy_consistent(k_bemf, k_t):
            raise ParameterError("K_BEMF", f"{k_bemf:g} V-s/rad is {k_bemf / consistent_K_BEMF(k_t):.4g} x "
                                 f"0.112985*K_T = {consistent_K_BEMF(k_t):g}",
                                 f"0.112985*K_T (or leave it out), or {K_BEMF_FREE} = true to keep it")
    return Parameters.from_mapping(values)
