"""``gimbal-mc validity``: where the first- and second-order sensitivity models stop
predicting the dispersed response (jobs.studies.validity)."""

from __future__ import annotations

from pathlib import Path

import click

from gimbal_mc.service.cli_common import (FloatRange, InputError, IntRange, NumberList, command, flag, option,
                                          preset_model_options, sample_progress)

MAX_SAMPLES = 100_000


#: dispersion levels, percent: click's type checks each and refuses repeats
LEVELS = NumberList("distinct percentages, 0 < level < 100", ok=lambda v: 0.0 < v < 100.0, distinct=True,
                    metavar="L1,L2,...")
GAINS = NumberList("distinct finite numbers", distinct=True, metavar="G1,G2,...")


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


def cmd_validity(args) -> int:
    from gimbal_mc.engine.params import SENSITIVITY_PARAMS
    from gimbal_mc.jobs.studies.validity import level_table, summary_lines, validity_report, write_report

    # levels, gains, samples, threshold, seed, t-end and out: click's types checked them
    levels, gains = args.levels, args.gains
    params = [p.strip() for p in args.params.split(",") if p.strip()]
    for p in params:
        if p not in SENSITIVITY_PARAMS:
            raise InputError("params", f"got {p!r}", "a subset of " + ", ".join(SENSITIVITY_PARAMS))
    if not params or len(set(params)) != len(params):
        raise InputError("params", f"got {args.params!r}", "a non-empty subset of " + ", ".join(SENSITIVITY_PARAMS))
    out = Path(args.out)
    nominal = parse_set(args.set)  # every input checked before the progress bar starts
    with sample_progress("validity", quiet=args.quiet) as progress:
        result = validity_report(levels, args.samples, gains=gains, seed=args.seed, t_end_s=args.t_end,
                                 params=params, threshold=args.threshold, nominal=nominal, progress=progress,
                                 preset=args.preset, **preset_model_options(args.preset))
    paths = write_report(result, out)
    if not args.quiet:
        for line in summary_lines(result):
            print(line)
        for gain in sorted(result.table["gain"].unique()):
            print(f"\nK_s = {gain:g}:")
            print("\n".join(level_table(result, gain)))
        print(f"-> {paths['table']}, {paths['figure']}, {paths['findings']}")
    return 0


COMMANDS = [command(
    "validity", cmd_validity,
    help="how far the sensitivity-based prediction can be trusted\n\n"
         "Paired Monte Carlo of simulated against predicted (first and second order) "
         "responses at each dispersion level of K_V, T_C, T_DL (uniform, +-level%): "
         "RMS trajectory, overshoot and settling-time errors, split by stick-slip.",
    short_help="how far the sensitivity-based prediction can be trusted",
    params=[
        option("--levels", type=LEVELS, default="5,10,15,20,25,30,40,50",
               help="dispersion levels, percent (default: 5,10,15,20,25,30,40,50)"),
        option("--samples", type=IntRange(2, MAX_SAMPLES), default=300,
               help="samples per level (default: 300)"),
        option("--gains", type=GAINS, default=None, help="K_s values (default: 0 and the preset's K_s)"),
        option("--params", default="K_V,T_C,T_DL", help="dispersed and differentiated parameters"),
        option("--threshold", type=FloatRange(0.0, 1.0, min_open=True, max_open=True), default=0.10,
               help="relative trajectory error at which the first order is no longer trusted (default: 0.10)"),
        option("--set", multiple=True, metavar="NAME=VALUE",
               help="replace a nominal parameter of the preset (repeatable), e.g. T_S=0: "
                    "nothing sticks at nominal"),
        option("--seed", type=IntRange(min=0), default=0),
        option("--t-end", type=FloatRange(min=0.0, min_open=True), default=150.0,
               help="horizon, s (default: 150.0)"),
        option("--out", type=click.Path(file_okay=False), default="validity",
               help="output directory (default: validity)"),
        option("--preset", default="paper", metavar="NAME|FILE",
               help="parameter preset: a shipped name or a preset .toml file (default: paper)"),
        flag("--quiet"),
    ])]
