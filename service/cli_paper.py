"""Subcommands ``calibrate``, ``paper`` and ``gain sweep`` / ``gain lq``.

``calibrate`` fits the `paper` preset to the paper's tables and writes the preset file;
``paper`` reruns the paper's experiments with the preset; ``gain`` designs the
sensitivity-feedback gain (a dispersed sweep, and the LQ design on the linearized plant).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import click

from gimbal_mc.service.cli_common import (FINITE, Choice, FloatRange, InputError, IntRange, NumberList, _jsonable,
                                          command, flag, option)


def _progress(quiet: bool):
    if quiet:
        return None
    import sys

    return lambda line: print(line, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------ calibrate

def _preset_out(raw: str) -> Path:
    """The preset file calibrate writes: the user's path, never a shipped preset inside the
    installed package (an upgrade would silently drop it, and every user would share it)."""
    from gimbal_mc.engine.params import shipped_preset_dir

    out = Path(raw)
    if out.suffix != ".toml":
        raise InputError("--out", f"{raw!r} is not a .toml file", "a path ending in .toml")
    shipped = Path(str(shipped_preset_dir())).resolve()
    if out.resolve().parent == shipped:
        raise InputError("--out", f"{out} is inside the shipped presets ({shipped})",
                         "a preset file outside the installed package; load it with --preset FILE")
    return out


def cmd_calibrate(args) -> int:
    from gimbal_mc.jobs.studies import calibration as cal

    _preset_out(args.out)  # refuse a shipped preset before the search, not after it
    if args.plant == "ssf":
        return _calibrate_ssf(args)
    derivatives = tuple(args.derivative or cal.DERIVATIVES)
    v_limits = list(args.v_limit or cal.V_LIMITS_V)  # VoltageLimit converted each ('none' is inf)
    stick_models = tuple(dict.fromkeys(args.stick_model or cal.STICK_MODELS))
    result = cal.calibrate(args.seed, popsize=args.popsize, maxiter=args.maxiter, derivatives=derivatives,
                           v_limits_V=v_limits, stick_models=stick_models, objective=args.objective,
                           progress=_progress(args.quiet), robust=args.robust)
    command = f"gimbal-mc calibrate --seed {args.seed} --popsize {args.popsize} --maxiter {args.maxiter}"
    if args.objective != "residuals":
        command += f" --objective {args.objective}"
    if args.stick_model:
        command += "".join(f" --stick-model {m}" for m in stick_models)
    if args.derivative:
        command += "".join(f" --derivative {d}" for d in derivatives)
    if args.v_limit:
        command += "".join(f" --v-limit {'none' if math.isinf(v) else f'{v:g}'}" for v in v_limits)
    if args.robust:
        command += " --robust"
    text = cal.preset_text(result, command=command)
    out = _preset_out(args.out)
    out.write_text(text)
    best = result.best
    if args.json:
        print(json.dumps(_jsonable({"objective": best.objective, "choice": best.choice.as_dict(),
                                    "parameters": best.parameters, "K_s_scale": best.K_s_scale,
                                    "residuals": cal.result_table(best.values).to_dict("records"),
                                    "acceptance": cal.acceptance(best.values), "out": str(out)}), indent=2))
        return 0
    print(cal.result_table(best.values).to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    print(f"objective (mean soft-L1 of residual/tolerance) {best.objective:.4f}; "
          f"acceptance violation {best.violation:.4f}; "
          f"RMS of residual/tolerance {float(cal.rms_of_values(best.values)):.4f}; choice {best.choice.as_dict()}; "
          f"K_s scale {best.K_s_scale:.4g}")
    for k, ok in cal.acceptance(best.values).items():
        print(f"  {'PASS' if ok else 'FAIL'}  {k}")
    print(f"written {out}")
    return 0


def _calibrate_ssf(args) -> int:
    from gimbal_mc.jobs.studies import calibration as cal
    from gimbal_mc.jobs.studies import ssf

    derivatives = tuple(args.derivative or cal.DERIVATIVES)
    fit = ssf.calibrate(args.seed, popsize=args.popsize, maxiter=args.maxiter, derivatives=derivatives,
                        progress=_progress(args.quiet))
    command = (f"gimbal-mc calibrate --plant ssf --seed {args.seed} --popsize {args.popsize} "
               f"--maxiter {args.maxiter}" + "".join(f" --derivative {d}" for d in args.derivative))
    out = _preset_out(args.out)
    out.write_text(ssf.preset_text(fit, command=command))
    c = fit.candidate
    acc = cal.acceptance(fit.values)
    if args.json:
        print(json.dumps(_jsonable({"score": fit.score, "candidate": c.__dict__, "stall_torque_inlbf": c.stall_torque(),
                                    "residuals": cal.result_table(fit.values).to_dict("records"),
                                    "acceptance": acc, "robustness": fit.robustness.rows, "out": str(out)}), indent=2))
        return 0
    print(cal.result_table(fit.values).to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    print(f"score {fit.score:.4f}; plant {c.__dict__}; stall torque {c.stall_torque():.4g} in-lbf")
    for k, ok in acc.items():
        print(f"  {'PASS' if ok else 'FAIL'}  {k}")
    print(fit.robustness.frame().to_string(index=False))
    print(f"written {out}")
    return 0


# ---------------------------------------------------------------------------- paper

def cmd_paper(args) -> int:
    from gimbal_mc.jobs.studies import hunting, paper

    levels = tuple(args.levels) if args.levels else paper.LEVELS_PCT
    paths = paper.run_paper(args.out, samples=args.samples, seed=args.seed, levels_pct=levels, preset=args.preset)
    paths["hunting"] = hunting.write_hunting(args.out, preset=args.preset)
    authority = None
    from gimbal_mc.engine import params as engine_params

    if engine_params.load_preset(args.preset).energy_consistent:
        from gimbal_mc.jobs.studies import ssf

        authority = ssf.authority_scan(args.preset)
        paths["authority"] = Path(args.out) / "authority.parquet"
        authority.to_parquet(paths["authority"], index=False)
    import pandas as pd

    from gimbal_mc.engine.params import energy_consistency

    motor = energy_consistency(paper.preset_setup(args.preset)[0])
    print(f"preset motor: {motor['note'] or 'energy-consistent, K_BEMF = 0.112985*K_T'}")

    tables = pd.read_parquet(paths["paper_tables"])
    wide = tables.pivot_table(index="case", columns=["source", "feedback"], values=["overshoot_pct", "settling_time_s"],
                              sort=False, dropna=False)
    pd.set_option("display.width", 200)
    print(wide.round(1).to_string())
    # the settling time beside the distance of the stuck angles from the band edge: a
    # margin of micro-radians says that settling time sits on a knife edge
    model = tables[tables["source"] == "model"]
    print("\nmodel settling time and band-edge margin of the stuck angle (rad; > 0 inside the band): "
          "final, and nearest the edge")
    print(model[["case", "feedback", "settling_time_s", "band_margin_rad", "nearest_band_margin_rad"]]
          .to_string(index=False, formatters={"settling_time_s": "{:.2f}".format,
                                              "band_margin_rad": "{:+.2e}".format,
                                              "nearest_band_margin_rad": "{:+.2e}".format}))
    robust = pd.read_parquet(paths["robustness"])
    criteria = [c for c in robust.columns if robust[c].dtype == bool]
    print("\nacceptance criteria with each fitted constant moved by +-1 % (no recalibration):")
    for i, c in enumerate(criteria, 1):
        print(f"  C{i}: {c}")
    shown = robust[["constant", "change_pct", *criteria, "criteria_met"]].rename(
        columns={c: f"C{i}" for i, c in enumerate(criteria, 1)})
    print(shown.replace({True: "PASS", False: "FAIL"}).to_string(index=False))
    print("\nthe hunting case (repeated stick-slip near the target; docs/CALIBRATION.md):")
    print("\n".join(hunting.hunting_lines(pd.read_parquet(paths["hunting"]))))
    if authority is not None:
        print("\nwhy a physical plant cannot reproduce the tables: W/O settling and its friction sensitivity "
              "against the drive's torque per volt (160 V bus, no current limit; NaN: not settled):")
        print(authority.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    curve = pd.read_parquet(paths["benefit_vs_level"])
    print(curve[["level_pct", "benefit_mean_s", "benefit_ci_low_s", "benefit_ci_high_s", "win_rate"]]
          .round(2).to_string(index=False))
    for p in paths.values():
        print(f"written {p}")
    return 0


# ----------------------------------------------------------------------------- gain

class VoltageLimit(click.ParamType):
    """``--v-limit``: 'none' (no limit, inf) or a voltage > 0."""

    name = "V"
    allowed = "'none' or a voltage > 0"

    def convert(self, value, param, ctx) -> float:
        if isinstance(value, float):
            return value
        if str(value).strip().lower() == "none":
            return math.inf
        try:
            v = float(value)
        except ValueError:
            self.fail(f"not a number: {value!r}", param, ctx)
        if not (math.isfinite(v) and v > 0):
            self.fail(f"got {value!r}", param, ctx)
        return v


#: dispersion levels in percent, each 0 <= level < 100
LEVELS = NumberList("comma-separated, each 0 <= level < 100", ok=lambda v: 0 <= v < 100, metavar="L1,L2,...")
GAIN_GRID = NumberList("comma-separated finite numbers", metavar="G1,G2,...")


def cmd_gain_sweep(args) -> int:
    import numpy as np

    from gimbal_mc.jobs.studies.gain_sweep import gain_sweep
    from gimbal_mc.jobs.studies.paper import preset_setup

    p, options, band = preset_setup(args.preset)
    gains = args.gains if args.gains else list(np.round(np.linspace(0.0, 2.0, 11) * p.K_s, 6) + 0.0)  # + 0.0: no -0
    curve = gain_sweep(gains, level=args.level / 100.0, samples=args.samples, seed=args.seed,
                       statistic_name=args.statistic, base=p, options=options, band_pct=band)
    if args.out:
        curve.to_parquet(args.out, index=False)
    if args.json:
        best = curve.loc[curve["best"]].iloc[0]
        print(json.dumps(_jsonable({"best_K_s": best["K_s"], "statistic": args.statistic,
                                    "curve": curve.to_dict("records")}), indent=2))
        return 0
    print(curve.round(3).to_string(index=False))
    best = curve.loc[curve["best"]].iloc[0]
    print(f"best K_s {best['K_s']:g} ({args.statistic} {best[args.statistic]:.3f}) at +-{args.level:g}%, "
          f"{args.samples} samples, seed {args.seed}")
    return 0


def cmd_gain_lq(args) -> int:
    from gimbal_mc.engine.gain_design import lq_design
    from gimbal_mc.jobs.studies.paper import preset_setup

    p, _, _ = preset_setup(args.preset)
    d = lq_design(p, q_beta=args.q_beta, q_z=args.q_z, q_s=args.q_s, r=args.r)
    doc = {"sensitivity_gain": d.sensitivity_gain, "gains": d.gains(), "stable": d.stable,
           "eigenvalues": [[float(e.real), float(e.imag)] for e in d.eigenvalues], "preset_K_s": p.K_s,
           "weights": {"q_beta": args.q_beta, "q_z": args.q_z, "q_s": float(d.Q[-1, -1]), "r": args.r}}
    if args.json:
        print(json.dumps(_jsonable(doc), indent=2))
        return 0
    for name, k in d.gains().items():
        print(f"K[{name}] = {k:.6g}")
    print("closed-loop eigenvalues (1/s): " + ", ".join(f"{e.real:.4g}{e.imag:+.4g}j" for e in d.eigenvalues))
    print(f"LQ sensitivity-feedback gain on d(beta_dot)/dK_V: {d.sensitivity_gain:.6g} "
          f"(preset K_s {p.K_s:.6g}); stable: {d.stable}")
    return 0


# ------------------------------------------------------------------------- commands

_GAIN = click.Group("gain", help="design the sensitivity-feedback gain", commands=[
    command("sweep", cmd_gain_sweep, "K_s minimizing a statistic at a dispersion level", [
        option("--level", type=FloatRange(0.0, 100.0, max_open=True), default=25.0,
               help="dispersion level, +- percent (default 25)"),
        option("--samples", type=IntRange(min=1), default=200, metavar="N", help="samples (default 200)"),
        option("--seed", type=IntRange(min=0), default=0),
        option("--gains", type=GAIN_GRID, default=None, help="gain grid (default 0..2x the preset K_s, 11 points)"),
        option("--statistic", default="p95_settling_time_s",
               type=Choice(("p95_settling_time_s", "mean_settling_time_s", "mean_quadratic_cost"))),
        option("--out", type=click.Path(dir_okay=False), metavar="FILE.parquet", help="write the curve"),
        flag("--json"),
        option("--preset", default="paper", metavar="NAME|FILE",
               help="parameter preset: a shipped name or a preset .toml file (default: paper)"),
    ]),
    # the weights' ranges are lq_design's (its messages name q_beta, q_z, q_s, r)
    command("lq", cmd_gain_lq, "LQ design on the linearized plant augmented with the sensitivity states", [
        option("--q-beta", type=FINITE, default=1.0, help="weight on beta^2 (default 1)"),
        option("--q-z", type=FINITE, default=1e-3, help="weight on the integral of the error squared (default 1e-3)"),
        option("--q-s", type=FINITE, default=None, help="weight on d(beta_dot)/dK_V squared (default q_beta*K_V^2)"),
        option("--r", type=FINITE, default=1e-8, help="weight on V_M^2 (default 1e-8)"),
        flag("--json"),
        option("--preset", default="paper", metavar="NAME|FILE",
               help="parameter preset: a shipped name or a preset .toml file (default: paper)"),
    ]),
])

COMMANDS = [
    command("calibrate", cmd_calibrate, "fit a preset's motor and inertia values to the paper's tables", [
        option("--seed", type=IntRange(min=0), default=0, help="differential evolution seed (default 0)"),
        option("--plant", type=Choice(("paper-fit", "ssf")), default="paper-fit",
               help="paper-fit (default): effective constants, free K_BEMF, searched model choices; ssf: a "
                    "physical plant held to the ranges of docs/CALIBRATION.md (energy-consistent motor, "
                    "120-160 V bus, current limit, filtered derivative)"),
        option("--out", required=True, type=click.Path(dir_okay=False), metavar="FILE.toml",
               help="preset file to write (never a shipped preset); use it with --preset FILE"),
        # the defaults are the settings the shipped paper preset was made with (its provenance)
        option("--popsize", type=IntRange(min=5), default=10, help="DE population per variable (default 10)"),
        option("--maxiter", type=IntRange(min=1), default=100, help="DE generations per outer choice (default 100)"),
        option("--derivative", multiple=True, type=Choice(("rate", "error")),
               help="derivative placements to search (repeatable; default both)"),
        option("--v-limit", multiple=True, type=VoltageLimit(), metavar="V",
               help="voltage limits to search: 'none' or volts (repeatable; default none and 3000)"),
        option("--stick-model", multiple=True, type=Choice(("exact", "band")),
               help="stick-slip models to search: the exact Karnopp model and/or a velocity band "
                    "(repeatable; default both)"),
        option("--objective", type=Choice(("residuals", "acceptance")), default="acceptance",
               help="residuals: the 20 table numbers; acceptance (default): the four acceptance "
                    "criteria first, the residuals as tie-break"),
        flag("--robust", "paper-fit: publish the best of the final population's 8 best whose acceptance criteria "
                         "all survive a +-1 % move of each fitted constant (ssf always does)"),
        flag("--quiet", "no progress lines"),
        flag("--json", "print JSON"),
    ]),
    command("paper", cmd_paper, "rerun the paper's experiments beside its tables", [
        option("--out", required=True, type=click.Path(file_okay=False), metavar="DIR", help="output directory"),
        option("--samples", type=IntRange(min=2), default=400, metavar="N",
               help="Monte Carlo samples per dispersion level (default 400)"),
        option("--seed", type=IntRange(min=0), default=0, help="sampling seed (default 0)"),
        option("--levels", type=LEVELS, default=None, help="dispersion levels in percent (default 0,2.5,...,30)"),
        option("--preset", default="paper", metavar="NAME|FILE",
               help="parameter preset: a shipped name or a preset .toml file (default: paper)"),
    ]),
    _GAIN,
]
