"""The campaign specification: one pydantic model, read from TOML, YAML or JSON files,
and the same schema as the REST body.

A campaign is a set of parameter samples (drawn from per-parameter dispersions, or a
one-at-a-time / grid design), each simulated at every gain in ``gains`` (common random
numbers: every gain sees the same samples), then judged against ``requirements``.

Choices this module fixes (see also :mod:`jobs.sampling`):

- Percent dispersions are relative to the preset's nominal value of the parameter.
- ``uniform{pct}``: uniform on ``nominal * (1 - pct/100) .. nominal * (1 + pct/100)``.
- ``normal{sigma_pct}``: normal, mean ``nominal``, standard deviation ``sigma_pct`` % of
  nominal.
- ``truncnormal{sigma_pct, low_pct, high_pct}``: that normal truncated to
  ``nominal * (1 - low_pct/100) .. nominal * (1 + high_pct/100)`` (both given as
  distances from nominal, >= 0).
- ``lognormal{sigma_pct}``: median ``nominal``, log-standard-deviation
  ``sigma_pct / 100``: ``ln X ~ N(ln nominal, sigma_pct/100)`` (``scipy.stats.lognorm(s=
  sigma_pct/100, scale=nominal)``). For small ``sigma_pct`` this is close to a
  coefficient of variation of ``sigma_pct`` %.
- A dispersion whose support reaches outside the parameter's physical range (the
  bounds in ``engine.params.PARAMETER_SPECS``) is refused unless ``truncate = true``;
  with ``truncate`` the distribution is truncated to the physical range (conditioned
  on it, not clipped: no probability mass piles up at the bound). ``normal`` always
  needs ``truncate`` (every parameter but ``K_s`` has a lower bound); ``lognormal`` is
  positive, so it needs it only for ``n_D`` (>= 1).
- ``one_at_a_time{pct=20, levels?}``: the nominal case plus, for each such parameter,
  one case per level (default ``[+pct, -pct]``), the other parameters at nominal:
  ``1 + sum(len(levels))`` cases, labelled ``"nominal"``, ``"K_V+20%"``, ``"K_V-20%"``...
  On ``K_V, T_C, T_DL, T_S`` at 20 % this is the paper's 9 cases.
- ``grid{pct_values}``: the Cartesian product of the listed levels over the grid
  parameters (PARAMETER_NAMES order, the last one varying fastest).
- Designs (``one_at_a_time``, ``grid``) are not mixed with random dispersions, and not
  with each other; ``fixed`` combines with anything. ``n_samples`` may be left out for
  a design (its size is the design's).
- ``correlation.matrix`` is a **Spearman rank** correlation matrix between the listed
  (continuously dispersed) parameters, imposed with a Gaussian copula; it is converted
  to the copula's Pearson correlation by ``2 sin(pi rho_s / 6)``.
- ``saltelli``: ``n_samples`` is SALib's base sample count ``N``; the design has
  ``N * (D + 2)`` rows (``calc_second_order = False``: first-order and total indices),
  ``D`` the number of dispersed parameters, all of which must be ``uniform``.
- ``K_s`` cannot be dispersed or fixed: the gains set it per run.
- ``requirements``: ``"<metric> <op> <limit>"`` with op one of ``<=, <, >=, >``; a NaN
  metric (e.g. an unsettled response's settling time) fails every requirement.
- ``levels_pct``: a sweep of the dispersion level. The campaign runs ``n_samples`` at
  each level; at level ``L`` every continuous dispersion's width is ``L`` % (``uniform``
  ``pct``, ``normal``/``lognormal``/``truncnormal`` ``sigma_pct``; truncnormal's bounds
  scale with its sigma), level 0 being the nominal parameters. Row ``i`` is level
  ``i // n_samples``, draw ``j = i % n_samples`` of it, and draw ``j`` uses the same
  uniforms at every level (common random numbers across levels, as across gains), so
  the benefit-against-level curve is paired too. Only for random dispersions, without
  adaptive stopping or the saltelli sampler; every level must be physical.
- ``adaptive``: sampling continues past ``n_samples`` (up to ``max_samples``) until the
  ``confidence`` half-width of the mean benefit of ``metric`` (W/O minus W) is below
  ``target_halfwidth_s`` for every non-zero gain. Only for the ``random`` and ``sobol`` samplers, whose sample
  ``i`` does not depend on the design size.
- ``prediction = {orders = [1, 2]}``: also predict the step metrics from the nominal
  run's sensitivities (jobs.prediction); only K_V, T_C, T_DL may then vary.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import operator
import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Callable, Literal, Mapping, Union

import numpy as np
from pydantic import (BaseModel, ConfigDict, Field, ValidationError, WithJsonSchema, field_validator,
                      model_serializer, model_validator)
from pydantic_core import InitErrorDetails, PydanticCustomError

from gimbal_mc.engine.metrics import METRIC_NAMES
from gimbal_mc.engine.params import (DEFAULT_PRESET, PRESET_ALIASES, is_shipped_preset, preset_options, PARAMETER_NAMES, PRESETS, SPEC_BY_NAME, ParameterError, ParameterSpec, SimOptions,
                           load_preset, make_options)
from gimbal_mc.jobs.prediction import PredictionOption, check_spec as check_prediction

#: Largest design (rows of the sample table) a campaign may have.
MAX_SAMPLES = 10_000_000
#: Largest seed (TOML integers are signed 64-bit).
MAX_SEED = 2**63 - 1
#: Saltelli design: second-order indices are not computed (N * (D + 2) rows).
SALTELLI_SECOND_ORDER = False

# Hard caps on what one spec may ask for. They bound the cost of validating it (a spec
# comes from the network) and refuse at submit what could only fail, or exhaust memory,
# at run time. A server may set lower limits (service.settings.Settings).
#: requirements per campaign, and characters per requirement string
MAX_REQUIREMENTS = 100
MAX_REQUIREMENT_CHARS = 200
#: gains per campaign: every gain multiplies the rows of every chunk in memory
MAX_GAINS = 64
#: values in one list of levels (one_at_a_time levels, grid pct_values, levels_pct)
MAX_LEVELS = 100
#: widest percent dispersion (uniform pct, normal/truncnormal sigma_pct and bounds): 10 x nominal
MAX_PCT = 1000.0
#: widest lognormal (log-standard-deviation 3: the 1e-6 quantiles are nominal / 2e6 and x 2e6)
MAX_LOGNORMAL_SIGMA_PCT = 300.0
#: largest step command, rad (16 turns), and largest event budget per sample
MAX_STEP_RAD = 100.0
MAX_EVENTS = 1_000_000

SAMPLERS = ("random", "lhs", "sobol", "saltelli")
CONTINUOUS_KINDS = ("uniform", "normal", "truncnormal", "lognormal")
DESIGN_KINDS = ("one_at_a_time", "grid")
REQUIREMENT_OPS: dict[str, Callable[[Any, Any], Any]] = {
    "<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt,
}
#: The parameter the gains set; it cannot be dispersed.
GAIN_PARAMETER = "K_s"

Finite = Annotated[float, Field(allow_inf_nan=False)]
PositivePct = Annotated[float, Field(gt=0, le=MAX_PCT, allow_inf_nan=False)]
NonNegativePct = Annotated[float, Field(ge=0, le=MAX_PCT, allow_inf_nan=False)]
LogSigmaPct = Annotated[float, Field(gt=0, le=MAX_LOGNORMAL_SIGMA_PCT, allow_inf_nan=False)]


def _custom(kind: str, template: str, **ctx: Any) -> PydanticCustomError:
    """A pydantic error whose message is ``template.format(**ctx)`` (str.format, so ``{x!r}`` works)."""
    return PydanticCustomError(kind, template.format(**ctx))


class _Strict(BaseModel):
    # strict: numbers stay numbers ("5" and true are refused where a number is due)
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


# --------------------------------------------------------------------------- dispersions

class Fixed(_Strict):
    """The parameter takes ``value`` (default: the preset's nominal) in every sample."""

    kind: Literal["fixed"] = "fixed"
    value: Finite | None = None


class Uniform(_Strict):
    """Uniform on nominal * (1 -/+ pct/100)."""

    kind: Literal["uniform"] = "uniform"
    pct: PositivePct
    truncate: bool = False


class Normal(_Strict):
    """Normal, mean nominal, standard deviation sigma_pct % of nominal."""

    kind: Literal["normal"] = "normal"
    sigma_pct: PositivePct
    truncate: bool = False


class TruncNormal(_Strict):
    """Normal(nominal, sigma_pct %) truncated to nominal * (1 - low_pct/100) .. nominal * (1 + high_pct/100)."""

    kind: Literal["truncnormal"] = "truncnormal"
    sigma_pct: PositivePct
    low_pct: NonNegativePct
    high_pct: NonNegativePct
    truncate: bool = False

    @model_validator(mode="after")
    def _width(self) -> "TruncNormal":
        if self.low_pct + self.high_pct <= 0:
            raise ValueError("low_pct + high_pct must be > 0 (the truncation interval is empty)")
        return self


class LogNormal(_Strict):
    """Median nominal, log-standard-deviation sigma_pct / 100."""

    kind: Literal["lognormal"] = "lognormal"
    sigma_pct: LogSigmaPct
    truncate: bool = False


class OneAtATime(_Strict):
    """One case per level (percent change from nominal), the other parameters at nominal."""

    kind: Literal["one_at_a_time"] = "one_at_a_time"
    pct: PositivePct = 20.0
    levels: list[Finite] | None = Field(default=None, min_length=1, max_length=MAX_LEVELS)

    @field_validator("levels")
    @classmethod
    def _levels(cls, v: list[float] | None) -> list[float] | None:
        if v is None:
            return v
        if any(x == 0 for x in v):
            raise ValueError("a level of 0 % is the nominal case, which is always run")
        if len(set(v)) != len(v):
            raise ValueError(f"levels must be distinct, got {v}")
        return v

    def level_list(self) -> list[float]:
        return list(self.levels) if self.levels is not None else [self.pct, -self.pct]


class Grid(_Strict):
    """Levels (percent change from nominal) of a full-factorial grid."""

    kind: Literal["grid"] = "grid"
    pct_values: list[Finite] = Field(min_length=1, max_length=MAX_LEVELS)

    @field_validator("pct_values")
    @classmethod
    def _distinct(cls, v: list[float]) -> list[float]:
        if len(set(v)) != len(v):
            raise ValueError(f"pct_values must be distinct, got {v}")
        return v


Dispersion = Annotated[Union[Fixed, Uniform, Normal, TruncNormal, LogNormal, OneAtATime, Grid],
                       Field(discriminator="kind")]


# --------------------------------------------------------------------------- correlation

class Correlation(_Strict):
    """Spearman rank correlation between dispersed parameters, imposed by a Gaussian copula."""

    params: list[str] = Field(min_length=2, max_length=len(PARAMETER_NAMES))
    matrix: list[list[Finite]] = Field(max_length=len(PARAMETER_NAMES))

    @model_validator(mode="after")
    def _check(self) -> "Correlation":
        n = len(self.params)
        if len(set(self.params)) != n:
            raise ValueError(f"params must be distinct, got {self.params}")
        if len(self.matrix) != n or any(len(row) != n for row in self.matrix):
            raise ValueError(f"matrix must be {n} x {n} (one row and column per entry of params)")
        m = np.asarray(self.matrix, dtype=float)
        for i in range(n):
            if m[i, i] != 1.0:
                raise ValueError(f"matrix[{i}][{i}] = {m[i, i]:g}: the diagonal must be 1")
            for j in range(i + 1, n):
                if abs(m[i, j] - m[j, i]) > 1e-12:
                    raise ValueError(f"matrix[{i}][{j}] = {m[i, j]:g} but matrix[{j}][{i}] = {m[j, i]:g}: "
                                     "the matrix must be symmetric")
                if not -1.0 < m[i, j] < 1.0:
                    raise ValueError(f"matrix[{i}][{j}] = {m[i, j]:g}: off-diagonal entries must lie in (-1, 1)")
        if np.linalg.eigvalsh(m).min() <= 1e-10:
            raise ValueError("matrix is not positive definite (smallest eigenvalue "
                             f"{np.linalg.eigvalsh(m).min():.3g})")
        if np.linalg.eigvalsh(self.pearson()).min() <= 1e-10:
            raise ValueError("matrix is not positive definite once converted to the copula's Pearson "
                             "correlation 2 sin(pi rho / 6)")
        return self

    def pearson(self) -> np.ndarray:
        """The Gaussian copula's correlation matrix, 2 sin(pi rho_s / 6)."""
        m = np.asarray(self.matrix, dtype=float)
        p = 2.0 * np.sin(np.pi * m / 6.0)
        np.fill_diagonal(p, 1.0)
        return (p + p.T) / 2.0

    def cholesky(self) -> np.ndarray:
        return np.linalg.cholesky(self.pearson())


# --------------------------------------------------------------------------- requirements

_REQUIREMENT_FORM = "'<metric> <op> <limit>', e.g. 'settling_time_2pct_s <= 40'"
_METRIC_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_OP_CHARS = "<>=!"


def parse_requirement(text: str) -> dict[str, Any]:
    """``"settling_time_2pct_s <= 40"`` -> ``{"metric": ..., "op": "<=", "limit": 40.0}``.

    Linear in the length of ``text`` (a spec comes from the network): one anchored
    match of the name, then plain string scanning; no pattern that can backtrack over
    the user's text. Longer than MAX_REQUIREMENT_CHARS is refused before any parsing."""
    if len(text) > MAX_REQUIREMENT_CHARS:
        raise _custom("requirement_too_long", "requirement of {n} characters: at most {cap} allowed ({form})",
                      n=len(text), cap=MAX_REQUIREMENT_CHARS, form=_REQUIREMENT_FORM)
    body = text.strip()
    m = _METRIC_NAME.match(body)
    rest = body[m.end():].lstrip() if m is not None else ""
    op_end = 0
    while op_end < len(rest) and rest[op_end] in _OP_CHARS:
        op_end += 1
    op, limit_text = rest[:op_end], rest[op_end:].strip()
    if m is None or not op and not limit_text:
        raise _custom("requirement_syntax", "requirement {text!r} is not of the form {form}", text=text,
                      form=_REQUIREMENT_FORM)
    metric = m.group(0)
    _check_metric(metric, f"requirement {text!r}")
    if op not in REQUIREMENT_OPS:
        raise _custom("requirement_operator", "requirement {text!r}: unsupported operator {op!r} (allowed: {allowed})",
                      text=text, op=op, allowed=", ".join(REQUIREMENT_OPS))
    try:
        limit = float(limit_text)
    except ValueError:
        limit = math.nan
    if not math.isfinite(limit):
        raise _custom("requirement_limit", "requirement {text!r}: the limit {limit!r} is not a finite number",
                      text=text, limit=limit_text)
    return {"metric": metric, "op": op, "limit": limit}


def _check_metric(metric: str, where: str) -> None:
    if metric not in METRIC_NAMES:
        raise _custom("unknown_metric", "{where}: unknown metric {metric!r} (allowed: {allowed})", where=where,
                      metric=metric, allowed=", ".join(METRIC_NAMES))


class Requirement(_Strict):
    """A limit on one metric. Written as ``"settling_time_2pct_s <= 40"``."""

    metric: str
    op: Literal["<=", "<", ">=", ">"]
    limit: Finite

    @model_validator(mode="before")
    @classmethod
    def _parse(cls, data: Any) -> Any:
        if isinstance(data, str):
            return parse_requirement(data)
        return data

    @field_validator("metric")
    @classmethod
    def _metric(cls, v: str) -> str:
        _check_metric(v, "requirement")
        return v

    @model_serializer(mode="plain")
    def _as_text(self) -> str:
        return str(self)

    def __str__(self) -> str:
        return f"{self.metric} {self.op} {self.limit!r}"

    def check(self, values: Any) -> np.ndarray:
        """Boolean array: which values meet the requirement (NaN never does)."""
        v = np.asarray(values, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            return np.asarray(REQUIREMENT_OPS[self.op](v, self.limit), dtype=bool)


RequirementField = Annotated[Requirement, WithJsonSchema({
    "anyOf": [
        {"type": "string", "maxLength": MAX_REQUIREMENT_CHARS,
         "pattern": r"^\s*[A-Za-z_][A-Za-z0-9_]*\s*(<=|<|>=|>)\s*\S+\s*$",
         "examples": ["settling_time_2pct_s <= 40", "overshoot_pct <= 15"]},
        {"type": "object", "additionalProperties": False, "required": ["metric", "op", "limit"],
         "properties": {"metric": {"enum": list(METRIC_NAMES)}, "op": {"enum": list(REQUIREMENT_OPS)},
                        "limit": {"type": "number"}}},
    ],
    "title": "Requirement",
})]


# --------------------------------------------------------------------------- adaptive

class Adaptive(_Strict):
    """Stop when the confidence half-width of the mean benefit of ``metric`` is below the target."""

    target_halfwidth_s: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    max_samples: Annotated[int, Field(ge=1, le=MAX_SAMPLES)]
    metric: str = "settling_time_2pct_s"
    confidence: Annotated[float, Field(gt=0, lt=1)] = 0.95

    @field_validator("metric")
    @classmethod
    def _metric(cls, v: str) -> str:
        _check_metric(v, "adaptive.metric")
        return v


# --------------------------------------------------------------------------- the campaign

@functools.lru_cache(maxsize=8)
def _nominal(preset: str) -> dict[str, float]:
    return load_preset(preset).as_dict()


def _fmt(v: float) -> str:
    return f"{v:.6g}"


#: SimOptions' field types (dataclass annotations, as strings)
_OPTION_TYPES = {f.name: str(f.type) for f in dataclasses.fields(SimOptions)}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _option_problem(name: str, value: Any) -> str | None:
    """Why ``options.<name> = value`` is refused before it reaches the engine, or None.

    The engine checks ranges; this adds what a REST body can get wrong and the engine
    would coerce or only fail on at run time: a bool or a string where a number is due,
    an integer beyond 64 bits, a step command or an event budget with no physical
    meaning. Unknown names are left to make_options, which lists the allowed ones."""
    kind = _OPTION_TYPES.get(name)
    if value is None or kind is None:
        return None
    if kind == "float" and not _is_number(value):
        return f"must be a number, got {type(value).__name__} {value!r} (allowed: a JSON number)"
    if kind == "int" and not (isinstance(value, int) and not isinstance(value, bool)):
        limit = f"1 <= {name} <= {MAX_EVENTS}" if name == "max_events" else "an integer"
        return f"must be an integer, got {type(value).__name__} {value!r} (allowed: {limit})"
    if kind == "bool" and not isinstance(value, bool):
        return f"must be true or false, got {type(value).__name__} {value!r} (allowed: a JSON boolean)"
    if kind == "str" and not isinstance(value, str):
        return f"must be a string, got {type(value).__name__}"
    if kind.startswith("tuple") and not (isinstance(value, list) and len(value) <= len(PARAMETER_NAMES)
                                         and all(isinstance(x, str) for x in value)):
        return f"must be a list of at most {len(PARAMETER_NAMES)} parameter names"
    if name == "step_rad" and _is_number(value) and math.isfinite(value) and abs(value) > MAX_STEP_RAD:
        return f"|step_rad| = {_fmt(abs(value))} rad exceeds {MAX_STEP_RAD:g} rad (allowed: 0 < |step_rad| <= {MAX_STEP_RAD:g})"
    if name == "max_events" and isinstance(value, int) and not 1 <= value <= MAX_EVENTS:
        return f"{value} is outside 1..{MAX_EVENTS} (allowed: 1 <= max_events <= {MAX_EVENTS})"
    return None


def _violates(spec: ParameterSpec, value: float, attained: bool = True) -> bool:
    """True if ``value`` (a support end, attained or only approached) is outside the physical range."""
    if attained and spec.strict:
        return not value > spec.lower
    return not value >= spec.lower


class VerdictOptions(_Strict):
    """What the verdict (jobs.verdict) compares: ``metric`` (default the 2 % settling time) and the
    ``worse_by`` thresholds, in the metric's unit (s by default), of P(W worse than W/O on the
    same sample by more than t)."""

    metric: str = "settling_time_2pct_s"
    worse_by: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] = Field(
        default_factory=lambda: [1.0, 5.0], min_length=1, max_length=10)

    @field_validator("metric")
    @classmethod
    def _metric(cls, v: str) -> str:
        _check_metric(v, "verdict.metric")
        return v


class CampaignSpec(BaseModel):
    """A dispersion campaign. See the module docstring for the meaning of every field."""

    # strict: numbers stay numbers ("5" or true for n_samples is refused, not coerced)
    model_config = ConfigDict(extra="forbid", strict=True)

    name: Annotated[str, Field(min_length=1, max_length=200)]
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)]
    n_samples: Annotated[int, Field(ge=1, le=MAX_SAMPLES)] | None = None
    preset: str = DEFAULT_PRESET
    t_end_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 150.0
    options: dict[str, Any] = Field(default_factory=dict)
    dispersions: dict[str, Dispersion] = Field(default_factory=dict)
    correlation: Correlation | None = None
    sampler: Literal["random", "lhs", "sobol", "saltelli"] = "random"
    #: default: [0, the preset's K_s] (W/O and W); filled in by validation
    gains: list[Finite] | None = Field(default=None, min_length=1, max_length=MAX_GAINS)
    requirements: list[RequirementField] = Field(default_factory=list, max_length=MAX_REQUIREMENTS)
    levels_pct: list[NonNegativePct] | None = Field(default=None, min_length=1, max_length=MAX_LEVELS)
    adaptive: Adaptive | None = None
    prediction: PredictionOption | None = None  # predicted metrics beside the simulated ones (jobs.prediction)
    verdict: VerdictOptions = Field(default_factory=VerdictOptions)  # jobs.verdict: metric, worse-by thresholds

    # ------------------------------------------------------------------ field checks

    @field_validator("preset")
    @classmethod
    def _preset(cls, v: str) -> str:
        if not is_shipped_preset(v):
            raise _custom("unknown_preset", "unknown preset {preset!r} (allowed: {allowed})", preset=v,
                          allowed=", ".join(PRESETS + tuple(PRESET_ALIASES)))
        return v

    @field_validator("gains")
    @classmethod
    def _gains(cls, v: list[float] | None) -> list[float] | None:
        if v is None:
            return None
        if 0.0 not in v:
            raise _custom(
                "gains_without_reference",
                "gains {gains} must include 0: K_s = 0 is the W/O (no sensitivity feedback) reference every "
                "other gain is compared with", gains=v)
        if len(set(v)) != len(v):
            raise _custom("duplicate_gains", "gains {gains} must be distinct", gains=v)
        return [float(g) + 0.0 for g in v]  # + 0.0 turns -0.0 into 0.0

    @field_validator("levels_pct")
    @classmethod
    def _levels(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and len(set(v)) != len(v):
            raise _custom("duplicate_levels", "levels_pct {levels} must be distinct", levels=v)
        return None if v is None else [float(x) + 0.0 for x in v]

    # ------------------------------------------------------------------ cross checks

    @model_validator(mode="after")
    def _cross_checks(self) -> "CampaignSpec":
        errors: list[InitErrorDetails] = []
        if self.gains is None:  # W/O and the preset's own gain (the calibrated effective K_s)
            k_s = float(_nominal(self.preset)[GAIN_PARAMETER]) + 0.0
            self.gains = [0.0] + ([k_s] if k_s != 0.0 else [])

        def err(_loc: tuple, _kind: str, _template: str, _input: Any, **ctx: Any) -> None:
            errors.append(InitErrorDetails(type=_custom(_kind, _template, **ctx), loc=_loc, input=_input))

        self._check_options(err)
        nominal = _nominal(self.preset)
        for name, d in self.dispersions.items():
            self._check_dispersion(name, d, nominal, err)
        if not errors:
            self._check_design(err)
        if not errors and self.levels_pct is not None:
            self._check_sweep(err)
        if not errors:
            check_prediction(self, err)
        if errors:
            raise ValidationError.from_exception_data(type(self).__name__, errors)
        return self

    def _check_options(self, err: Callable[..., None]) -> None:
        if "t_end_s" in self.options:
            err(("options", "t_end_s"), "option_conflict", "set t_end_s at the top level of the spec, not in options",
                self.options["t_end_s"])
            return
        for name, value in self.options.items():
            problem = _option_problem(name, value)
            if problem is not None:
                err(("options", name), "invalid_option", "options.{name}: {problem}", value, name=name,
                    problem=problem)
                return
        try:
            make_options(t_end_s=self.t_end_s, **{**preset_options(self.preset), **self._given_options()})
        except ParameterError as e:
            loc = ("t_end_s",) if e.field == "t_end_s" else ("options", e.field)
            message = str(e).removeprefix(f"{e.field}: ")
            err(loc, "invalid_option", "{where}: {message}", self.options.get(e.field, self.t_end_s),
                where=".".join(loc), message=message)
        except TypeError as e:  # e.g. a non-list plant_sensitivities
            err(("options",), "invalid_option", "options: {message}", self.options, message=str(e))

    def _check_dispersion(self, name: str, d: Any, nominal: dict[str, float], err: Callable[..., None]) -> None:
        loc = ("dispersions", name)
        if name not in SPEC_BY_NAME:
            err(loc, "unknown_parameter", "dispersions.{name}: unknown parameter {name!r} (allowed: {allowed})", name,
                name=name, allowed=", ".join(p for p in PARAMETER_NAMES if p != GAIN_PARAMETER))
            return
        if name == GAIN_PARAMETER:
            err(loc, "gain_parameter", "dispersions.{name}: K_s is set per run by gains; list the gains to compare "
                "in gains instead", name, name=name)
            return
        pspec = SPEC_BY_NAME[name]
        nom = nominal[name]
        unit = f" {pspec.unit}" if pspec.unit else ""
        where = f"dispersions.{name}"

        def nonphysical(what: str, value: float, hint: str) -> None:
            err(loc, "non_physical_dispersion",
                "{where}: {what} reaches {value}{unit}, outside the physical range of {name} ({allowed}); {hint}",
                d.kind, where=where, what=what, value=_fmt(value), unit=unit, name=name, allowed=pspec.allowed,
                hint=hint)

        truncate_hint = ("set truncate = true to truncate the distribution to the physical range, "
                         "or narrow it")
        if d.kind == "fixed":
            if d.value is not None and _violates(pspec, d.value):
                err(loc + ("value",), "non_physical_value", "{where}.value: {value}{unit} is outside the physical "
                    "range of {name} ({allowed})", d.value, where=where, value=_fmt(d.value), unit=unit, name=name,
                    allowed=pspec.allowed)
            return
        if not nom > 0:
            err(loc, "zero_nominal", "{where}: a percent dispersion needs a positive nominal value; the preset's "
                "{name} is {nominal}", d.kind, where=where, name=name, nominal=_fmt(nom))
            return
        if d.kind == "uniform":
            low = nom * (1 - d.pct / 100)
            if not d.truncate and _violates(pspec, low):
                nonphysical(f"uniform ±{_fmt(d.pct)}% of nominal {_fmt(nom)}{unit}", low, truncate_hint)
        elif d.kind == "normal":
            if not d.truncate and pspec.lower > -math.inf:
                err(loc, "non_physical_dispersion",
                    "{where}: a normal distribution is unbounded and can make {name} leave its physical range "
                    "({allowed}); set truncate = true (normal truncated at the bound), or use truncnormal or "
                    "lognormal", d.kind, where=where, name=name, allowed=pspec.allowed)
        elif d.kind == "truncnormal":
            low = nom * (1 - d.low_pct / 100)
            if not d.truncate and _violates(pspec, low):
                nonphysical(f"truncnormal down to -{_fmt(d.low_pct)}% of nominal {_fmt(nom)}{unit}", low,
                            "set truncate = true to truncate at the physical bound, or reduce low_pct")
        elif d.kind == "lognormal":
            if not d.truncate and _violates(pspec, 0.0, attained=False):
                nonphysical("lognormal (support from 0)", 0.0, truncate_hint)
        elif d.kind in DESIGN_KINDS:
            levels = d.level_list() if d.kind == "one_at_a_time" else d.pct_values
            for level in levels:
                value = nom * (1 + level / 100)
                if _violates(pspec, value):
                    nonphysical(f"the {level:+g}% level of nominal {_fmt(nom)}{unit}", value,
                                "remove or reduce that level (a design level cannot be truncated)")
                    break

    def _check_design(self, err: Callable[..., None]) -> None:
        kinds = {d.kind for d in self.dispersions.values()}
        continuous = kinds & set(CONTINUOUS_KINDS)
        designs = kinds & set(DESIGN_KINDS)
        if len(designs) > 1:
            err(("dispersions",), "mixed_design", "dispersions: one_at_a_time and grid cannot be combined in one "
                "campaign", None)
            return
        if designs and continuous:
            err(("dispersions",), "mixed_design", "dispersions: a {design} design cannot be combined with random "
                "dispersions ({kinds}); run them as separate campaigns", None, design=designs.pop(),
                kinds=", ".join(sorted(continuous)))
            return
        design = self.design
        if design in DESIGN_KINDS and self.design_size() > MAX_SAMPLES:
            err(("dispersions",), "too_many_samples", "dispersions: the {design} design has {size} cases, more "
                "than {cap}", None, design=design, size=self.design_size(), cap=MAX_SAMPLES)
            return
        if self.correlation is not None:
            for p in self.correlation.params:
                d = self.dispersions.get(p)
                if d is None or d.kind not in CONTINUOUS_KINDS:
                    err(("correlation", "params"), "correlation_param", "correlation.params: {name!r} is not "
                        "dispersed with a continuous distribution ({kinds})", p, name=p,
                        kinds=", ".join(CONTINUOUS_KINDS))
                    return
            if self.sampler == "saltelli":
                err(("correlation",), "correlation_saltelli", "correlation: the saltelli sampler (Sobol indices) "
                    "needs independent parameters; remove the correlation or use another sampler", None)
        if design in DESIGN_KINDS + ("nominal",):
            what = "nothing is dispersed" if design == "nominal" else f"the {design} design"
            if self.sampler != "random":
                err(("sampler",), "sampler_design", "sampler: {what}: the sampler applies only to random "
                    "dispersions", self.sampler, what=what)
            if self.n_samples is not None and self.n_samples != self.design_size():
                err(("n_samples",), "n_samples_design", "n_samples: {what} has {size} case(s); leave n_samples out "
                    "or set it to {size}", self.n_samples, what=what, size=self.design_size())
            if self.adaptive is not None:
                err(("adaptive",), "adaptive_design", "adaptive: {what}: adaptive stopping needs random "
                    "dispersions", None, what=what)
            return
        if self.n_samples is None:
            err(("n_samples",), "missing", "n_samples: required when parameters are randomly dispersed", None)
            return
        if self.sampler == "saltelli":
            bad = [p for p, d in self.dispersions.items() if d.kind not in ("uniform", "fixed")]
            if bad:
                err(("sampler",), "saltelli_uniform", "sampler: saltelli (Sobol indices) takes uniform dispersions "
                    "only, not: {names}", self.sampler, names=", ".join(bad))
                return
            if self.design_size() > MAX_SAMPLES:
                err(("n_samples",), "too_many_samples", "n_samples: the saltelli design has N * (D + 2) = {size} "
                    "rows, more than {cap}", self.n_samples, size=self.design_size(), cap=MAX_SAMPLES)
        if self.adaptive is not None:
            if self.sampler not in ("random", "sobol"):
                err(("adaptive",), "adaptive_sampler", "adaptive: adaptive stopping needs a sampler whose sample i "
                    "does not depend on the sample count (random or sobol), not {sampler}", None,
                    sampler=self.sampler)
            elif self.adaptive.max_samples < self.n_samples:
                err(("adaptive", "max_samples"), "adaptive_cap", "adaptive.max_samples ({cap}) must be >= n_samples "
                    "({n})", self.adaptive.max_samples, cap=self.adaptive.max_samples, n=self.n_samples)

    def _check_sweep(self, err: Callable[..., None]) -> None:
        if self.design != "sampled":
            err(("levels_pct",), "sweep_design", "levels_pct: a level sweep scales random dispersions; this "
                "campaign has {design}", self.levels_pct,
                design="none" if self.design == "nominal" else f"a {self.design} design")
            return
        if self.adaptive is not None:
            err(("levels_pct",), "sweep_adaptive", "levels_pct: a level sweep runs n_samples at every level; "
                "remove adaptive (adaptive stopping) or levels_pct", self.levels_pct)
            return
        if self.sampler == "saltelli":
            err(("levels_pct",), "sweep_saltelli", "levels_pct: the saltelli sampler (Sobol indices) is for one "
                "dispersion level; use random, lhs or sobol", self.levels_pct)
            return
        if self.design_size() > MAX_SAMPLES:
            err(("levels_pct",), "too_many_samples", "levels_pct: {levels} levels x n_samples = {size} rows, more "
                "than {cap}", self.levels_pct, levels=len(self.levels_pct), size=self.design_size(), cap=MAX_SAMPLES)
            return
        for level in self.levels_pct:
            if level == 0:
                continue
            try:
                self.at_level(level)
            except ValidationError as exc:
                first = exc.errors()[0]
                err(("levels_pct",), "sweep_level", "levels_pct: at the {level}% level, {message}", level,
                    level=_fmt(level), message=first["msg"])
                return

    # ------------------------------------------------------------------ sweeps

    def at_level(self, level_pct: float) -> "CampaignSpec":
        """The one-level campaign of a sweep: every continuous dispersion ``level_pct`` wide
        (see the module docstring). Not defined for level 0 (the nominal parameters)."""
        if not level_pct > 0:
            raise ValueError(f"at_level: the level must be > 0, got {level_pct}")
        data = self.model_dump(mode="json")
        data["levels_pct"] = None
        for name, d in data["dispersions"].items():
            kind = d["kind"]
            if kind == "uniform":
                d["pct"] = level_pct
            elif kind in ("normal", "lognormal"):
                d["sigma_pct"] = level_pct
            elif kind == "truncnormal":
                scale = level_pct / d["sigma_pct"]
                d.update(sigma_pct=level_pct, low_pct=d["low_pct"] * scale, high_pct=d["high_pct"] * scale)
        return type(self).model_validate(data)

    def sweep_levels(self) -> list[float] | None:
        """The swept dispersion levels in %, or None for a one-level campaign."""
        return None if self.levels_pct is None else list(self.levels_pct)

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> "CampaignSpec":
        """Validate a mapping (a parsed file or a REST body)."""
        return cls.model_validate(dict(data))

    # ------------------------------------------------------------------ derived

    def _given_options(self) -> dict[str, Any]:
        return {k: v for k, v in self.options.items() if v is not None}

    def sim_options(self) -> SimOptions:
        """The options of every run: the spec's own over the preset's [options]."""
        return make_options(t_end_s=self.t_end_s, **{**preset_options(self.preset), **self._given_options()})

    def simulate_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``engine.simulate`` (all but ``gain``)."""
        return {"preset": self.preset, "t_end_s": self.t_end_s, **self._given_options()}

    def nominal(self) -> dict[str, float]:
        """The preset's parameter values."""
        return dict(_nominal(self.preset))

    @property
    def design(self) -> str:
        """``"one_at_a_time"``, ``"grid"``, ``"nominal"`` (nothing dispersed) or ``"sampled"`` (random
        dispersions, drawn by ``sampler``)."""
        kinds = {d.kind for d in self.dispersions.values()}
        for k in DESIGN_KINDS:
            if k in kinds:
                return k
        return "sampled" if kinds & set(CONTINUOUS_KINDS) else "nominal"

    def dispersed_params(self) -> tuple[str, ...]:
        """Continuously dispersed parameters, PARAMETER_NAMES order (the sampler's dimensions)."""
        return tuple(p for p in PARAMETER_NAMES if p in self.dispersions
                     and self.dispersions[p].kind in CONTINUOUS_KINDS)

    def design_params(self) -> tuple[str, ...]:
        """Parameters of a one_at_a_time or grid design, PARAMETER_NAMES order."""
        return tuple(p for p in PARAMETER_NAMES if p in self.dispersions
                     and self.dispersions[p].kind in DESIGN_KINDS)

    def fixed_params(self) -> dict[str, float]:
        nominal = _nominal(self.preset)
        return {p: (d.value if d.value is not None else nominal[p]) for p in PARAMETER_NAMES
                if (d := self.dispersions.get(p)) is not None and d.kind == "fixed"}

    def parameter_columns(self) -> list[str]:
        """The parameter columns of :func:`jobs.sampling.draw` (pass ``df[cols]`` to ``engine.simulate``)."""
        return [p for p in PARAMETER_NAMES if p in self.dispersions]

    def design_size(self) -> int:
        """Rows of the sample table: n_samples, the design's case count, or N * (D + 2) for saltelli."""
        design = self.design
        if design == "nominal":
            return 1
        if design == "one_at_a_time":
            return 1 + sum(len(self.dispersions[p].level_list()) for p in self.design_params())
        if design == "grid":
            return math.prod(len(self.dispersions[p].pct_values) for p in self.design_params())
        assert self.n_samples is not None
        if self.sampler == "saltelli":
            d = len(self.dispersed_params())
            return self.n_samples * (2 * d + 2 if SALTELLI_SECOND_ORDER else d + 2)
        return self.n_samples * (len(self.levels_pct) if self.levels_pct is not None else 1)

    def max_size(self) -> int:
        """The most rows that may be drawn: adaptive.max_samples with adaptive stopping, else design_size()."""
        return self.adaptive.max_samples if self.adaptive is not None else self.design_size()

    def uniform_bounds(self, name: str) -> tuple[float, float]:
        """Support of parameter ``name``'s uniform dispersion (after truncation to the physical range)."""
        d = self.dispersions[name]
        nom = self.nominal()[name]
        lo, hi = nom * (1 - d.pct / 100), nom * (1 + d.pct / 100)
        if d.truncate:
            lo = max(lo, SPEC_BY_NAME[name].lower)
        return lo, hi

    def saltelli_problem(self) -> dict[str, Any]:
        """SALib's problem dict (names and bounds of the uniform dispersions)."""
        names = list(self.dispersed_params())
        return {"num_vars": len(names), "names": names, "bounds": [list(self.uniform_bounds(p)) for p in names]}


# --------------------------------------------------------------------------- files

class SpecFileError(ValueError):
    """A spec file cannot be read or parsed (validation errors are pydantic ValidationErrors)."""


def load_spec(path: str | Path) -> CampaignSpec:
    """Read a campaign spec from a .toml, .yaml/.yml or .json file."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SpecFileError(f"{path}: cannot read: {e}") from e
    except UnicodeDecodeError as e:  # a ValueError, not an OSError: a binary or Latin-1 file
        raise SpecFileError(f"{path}: not UTF-8 text (byte {e.start}: {e.reason}); save the spec as UTF-8") from None
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            raise SpecFileError(f"{path}: unknown spec format {suffix!r} (allowed: .toml, .yaml, .yml, .json)")
    except SpecFileError:
        raise
    except Exception as e:  # tomllib.TOMLDecodeError, yaml.YAMLError, json.JSONDecodeError
        raise SpecFileError(f"{path}: cannot parse: {e}") from e
    if not isinstance(data, dict):
        raise SpecFileError(f"{path}: the top level must be a table/mapping, got {type(data).__name__}")
    return CampaignSpec.from_mapping(data)
