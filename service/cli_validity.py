"""``gimbal-mc validity``: where the first- and second-order sensitivity models stop
predicting the dispersed response (jobs.studies.validity)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from gimbal_mc.service.cli import InputError

MAX_SAMPLES = 100_000


def _float_list(field: str, raw: str, allowed: str) -> list[float]:
    try:
        values = [float(x) for x in raw.split(",") if x.strip()]
    except ValueError:
        raise InputError(field, f"not a comma-separated list of numbers: {raw!r}", allowed) from None
    if not values:
        raise InputError(field, "empty", allowed)
    if len(set(values)) != len(values):
        raise InputError(field, f"repeated values in {raw!r}", allowed)
    return values


def parse_levels(raw: str) -> list[float]:
    allowed = "distinct percentages, 0 < level < 100"
    levels = _float_list("levels", raw, allowed)
    for v in levels:
        if not (math.isfinite(v) and 0.0 < v < 100.0):
            raise InputError("levels", f"got {v:g}", allowed)
    return levels


def parse_gains(raw: str | None) -> list[float] | None:
    if raw is None:
        return None
    gains = _float_list("gains", raw, "distinct finite numbers")
    for g in gains:
        if not math.isfinite(g):
            raise InputError("gains", f"got {g}", "distinct finite numbers")
    return gains


def parse_set(items: list[str]) -> dict[str, float]:
    from gimbal_mc.engine.params import PARAMETER_NAMES

    allowed = ", ".join(p for p in PARAMETER_NAMES if p != "K_s")
    out = {}
    for item in items:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep:
            raise InputError("--set", f"expected NAME=VALUE, got {item!r}", "NAME=VALUE")
        if name not in PARAMETER_NAMES or name == "K_s":
            raise InputError("--set", f"unknown parameter {name!r} (K_s is set by --gains)", allowed)
        try:
            out[name] = float(raw)
        except ValueError:
            raise InputError(name, f"not a number: {raw!r}", "a number") from None
    return out


def cmd_validity(args: argparse.Namespace) -> int:
    from gimbal_mc.engine.params import SENSITIVITY_PARAMS
    from gimbal_mc.jobs.studies.validity import level_table, summary_lines, validity_report, write_report

    levels = parse_levels(args.levels)
    gains = parse_gains(args.gains)
    if not 2 <= args.samples <= MAX_SAMPLES:
        raise InputError("samples", f"got {args.samples}", f"2..{MAX_SAMPLES}")
    if not (math.isfinite(args.threshold) and 0.0 < args.threshold < 1.0):
        raise InputError("threshold", f"got {args.threshold}", "0 < threshold < 1")
    if args.seed < 0:
        raise InputError("seed", f"got {args.seed}", ">= 0")
    if not (math.isfinite(args.t_end) and args.t_end > 0):
        raise InputError("t-end", f"got {args.t_end}", "> 0 s")
    params = [p.strip() for p in args.params.split(",") if p.strip()]
    for p in params:
        if p not in SENSITIVITY_PARAMS:
            raise InputError("params", f"got {p!r}", "a subset of " + ", ".join(SENSITIVITY_PARAMS))
    if not params or len(set(params)) != len(params):
        raise InputError("params", f"got {args.params!r}", "a non-empty subset of " + ", ".join(SENSITIVITY_PARAMS))
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError("out", f"{out} exists and is not a directory", "a directory")
    from gimbal_mc.service.cli import sample_progress

    nominal = parse_set(args.set)  # every input checked before the progress bar starts
    with sample_progress("validity", quiet=args.quiet) as progress:
        result = validity_report(levels, args.samples, gains=gains, seed=args.seed, t_end_s=args.t_end,
                                 params=params, threshold=args.threshold, nominal=nominal, progress=progress)
    paths = write_report(result, out)
    if not args.quiet:
        for line in summary_lines(result):
            print(line)
        for gain in sorted(result.table["gain"].unique()):
            print(f"\nK_s = {gain:g}:")
            print("\n".join(level_table(result, gain)))
        print(f"-> {paths['table']}, {paths['figure']}, {paths['findings']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validity", help="how far the sensitivity-based prediction can be trusted",
                       description="Paired Monte Carlo of simulated against predicted (first and second order) "
                                   "responses at each dispersion level of K_V, T_C, T_DL (uniform, +-level%): "
                                   "RMS trajectory, overshoot and settling-time errors, split by stick-slip.")
    p.add_argument("--levels", default="5,10,15,20,25,30,40,50",
                   help="dispersion levels, percent (default: %(default)s)")
    p.add_argument("--samples", type=int, default=300, help="samples per level (default: %(default)s)")
    p.add_argument("--gains", default=None, help="K_s values (default: 0 and the preset's K_s)")
    p.add_argument("--params", default="K_V,T_C,T_DL", help="dispersed and differentiated parameters")
    p.add_argument("--threshold", type=float, default=0.10,
                   help="relative trajectory error at which the first order is no longer trusted (default: 0.10)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="replace a nominal parameter of the preset (repeatable), e.g. T_S=0: nothing sticks at nominal")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--t-end", type=float, default=150.0, dest="t_end", help="horizon, s (default: %(default)s)")
    p.add_argument("--out", default="validity", help="output directory (default: %(default)s)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_validity)
