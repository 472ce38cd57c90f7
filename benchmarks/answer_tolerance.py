"""Does the main job's answer depend on the engine's tolerance?

    python benchmarks/answer_tolerance.py [SPEC] [--rtol 1e-6] [--samples N]

Runs the campaign SPEC (default examples/dispersion-25pct.toml, the README's main job)
twice with ``jobs.run.run_campaign``, at the spec's options and with ``options.rtol``
set to ``--rtol``, on the same samples, and prints for each the verdict's figures (the
paired mean benefit W - W/O of 2 % settling with its CI, the win rate, the paired p95 and
p99 differences, the worst W run, the pairs W is worse in by more than 1 s and 5 s, the
Wilks 95/95 bounds), then, per gain, how many runs differ between the two
by more than 0.01 s in 2 % settling time, in stick count or in status, and the largest
settling difference with its sample. ``--samples`` runs the first N samples only;
``--preset NAME`` runs the spec on that preset, at K_s = 0 and the preset's K_s.
``--worst N`` then runs the N pairs where W is slowest against W/O (the verdict's worst
pairs, at the spec's options) on the reference model (Radau, rtol 1e-10), both gains.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def headline(out: Path) -> list[str]:
    lines = []
    for g in json.loads((out / "verdict.json").read_text())["gains"]:
        m, q = g["mean_diff"], g["quantile_diffs"]
        lines.append(f"  gain {g['gain']:.6g}: mean {m['estimate']:+.4f} s (CI {m['ci_low']:+.4f} to "
                     f"{m['ci_high']:+.4f}), win rate {g['win_rate']['estimate']:.4f}, "
                     f"p95 {q['p95']['estimate']:+.4f} s, p99 {q['p99']['estimate']:+.4f} s "
                     f"(CI {q['p99']['ci_low']:+.4f} to {q['p99']['ci_high']:+.4f}), worst W {g['max']['gain']:.4f} s, "
                     + ", ".join(f"worse by > {w['threshold']:g} s in {w['n_worse']}" for w in g["worse_by"])
                     + f", Wilks 95/95 W {g['wilks_95_95']['gain']:.4f} s, W/O {g['wilks_95_95']['baseline']:.4f} s")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("spec", nargs="?", default=str(ROOT / "examples" / "dispersion-25pct.toml"))
    ap.add_argument("--rtol", type=float, default=1e-6)
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--preset", default=None)
    ap.add_argument("--worst", type=int, default=0)
    a = ap.parse_args(argv)

    import pandas as pd

    from gimbal_mc.jobs.run import run_campaign
    from gimbal_mc.jobs.spec import load_spec

    spec = load_spec(a.spec)
    if a.samples is not None:
        spec = spec.model_copy(update={"n_samples": a.samples})
    if a.preset is not None:
        from gimbal_mc.engine import load_preset
        spec = spec.model_copy(update={"preset": a.preset, "gains": [0.0, load_preset(a.preset).K_s]})
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, options in (("spec's options", dict(spec.options)), (f"rtol {a.rtol:g}",
                                                                         {**spec.options, "rtol": a.rtol})):
            s = spec.model_copy(update={"options": options})
            out = Path(tmp) / label.replace(" ", "_").replace("'", "")
            run_campaign(s, out)
            print(f"{label}:")
            print("\n".join(headline(out)))
            runs[label] = pd.read_parquet(out / "runs.parquet").sort_values(["gain", "sample"]).reset_index(drop=True)
    a_, b_ = runs.values()
    for g in sorted(a_.gain.unique()):
        m = (a_.gain == g).to_numpy()
        d = (a_.settling_time_2pct_s - b_.settling_time_2pct_s).abs().to_numpy()[m]
        worst = int(d.argmax())
        print(f"gain {g:.6g}: of {int(m.sum())} runs, 2 % settling differs by > 0.01 s on {int((d > 0.01).sum())} "
              f"(largest {d[worst]:.3g} s, sample {int(a_.loc[m, 'sample'].iloc[worst])}), stick count on "
              f"{int((a_.stick_count != b_.stick_count).to_numpy()[m].sum())}, status on "
              f"{int((a_.status != b_.status).to_numpy()[m].sum())}")
    if a.worst:
        worst_pairs(spec, a_, a.worst)
    return 0


def worst_pairs(spec, runs, n: int) -> None:
    """The n pairs with the largest W - W/O 2 % settling of the first nonzero gain, each
    gain's run against the reference model."""
    from gimbal_mc.engine import load_preset
    from gimbal_mc.engine.params import FRICTION_NAMES
    from gimbal_mc.engine.reference import reference_run

    base = load_preset(spec.preset)
    gain = next(g for g in spec.gains if g != 0.0)
    w = runs[runs.gain == gain].set_index("sample")
    wo = runs[runs.gain == 0.0].set_index("sample")
    diff = (w.settling_time_2pct_s - wo.settling_time_2pct_s).sort_values(ascending=False)
    opts = spec.sim_options()
    print(f"the {n} worst pairs (W - W/O 2 % settling) against the reference (Radau, rtol 1e-10):")
    for sample in diff.index[:n]:
        parts = []
        for g, row in ((0.0, wo.loc[sample]), (gain, w.loc[sample])):
            p = base.replace(**{k: float(row[k]) for k in FRICTION_NAMES}, K_s=g)
            m = reference_run(p, opts).metrics
            parts.append(f"K_s {g:.6g}: {row.settling_time_2pct_s:.4f} s, {row.stick_count:.0f} sticks "
                         f"(reference {m['settling_time_2pct_s']:.4f} s, {m['stick_count']:.0f})")
        print(f"  sample {sample}: W - W/O {diff[sample]:+.3f} s; " + "; ".join(parts), flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
