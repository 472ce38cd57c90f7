"""The verdict: what a campaign's statistics say about W against W/O, in a few sentences.

Built only from the computed tables (jobs.stats), per non-zero gain and per dispersion
level: nothing is concluded in advance. A comparison is "better" when its 95 % interval
of the paired difference lies wholly on the better side of 0 (jobs.metric_info gives the
side), "worse" when it lies wholly on the other, and "not clearly different" otherwise.
"The mean" is the paired mean difference (t interval); "the tail" is the paired p95
difference (paired bootstrap), the reading a p95 or 95/95 certification depends on.

The level claim (a level sweep): the paper says the benefit is little below 5 % and much
near 25 %. It is checked, for the mean and for the p95, as: the benefit at the level
nearest 25 % is significant (its interval excludes 0 on the better side) and the benefit
at every level below 5 % is less than :data:`LITTLE_SHARE` of it.

:func:`build_verdict` returns a JSON-able dict: ``metric``, ``sentences`` (the whole
verdict, in order), ``gains`` (one entry per (level, gain): the numbers behind the
sentences, incl. ``quantile_diffs`` {p50, p90, p95, p99: {estimate, ci_low, ci_high}})
and, for a sweep, ``level_claim``.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import pandas as pd

from gimbal_mc.jobs import metric_info

#: "little benefit" below 5 %: less than this share of the benefit near 25 %
LITTLE_SHARE = 0.5
CLAIM_LOW_BELOW_PCT = 5.0
CLAIM_HIGH_NEAR_PCT = 25.0


def _num(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _f(x: float | None, unit: str = "", signed: bool = False) -> str:
    if x is None:
        return "n/a"
    text = f"{x:+.3g}" if signed else f"{x:.3g}"
    if abs(x) >= 1000:
        text = f"{x:+,.0f}" if signed else f"{x:,.0f}"
    return f"{text} {unit}".rstrip() if unit and unit != "1" else text


def _pct(p: float | None) -> str:
    return "n/a" if p is None else f"{100 * p:.1f} %"


def classify(low: float | None, high: float | None, better_sign: float) -> str:
    """"better", "worse" or "not clearly different" from the interval of a paired difference."""
    if low is None or high is None or better_sign == 0:
        return "not clearly different"
    if better_sign < 0:
        return "better" if high < 0 else "worse" if low > 0 else "not clearly different"
    return "better" if low > 0 else "worse" if high < 0 else "not clearly different"


def mean_tail_phrase(mean: str, tail: str) -> str:
    """e.g. "better in the mean, worse in the tail" or "better in the mean and in the tail"."""
    if mean == tail:
        return f"{mean} in the mean and in the tail"
    return f"{mean} in the mean, {tail} in the tail"


def _rows(frame: pd.DataFrame | None, **match) -> pd.DataFrame:
    if frame is None or frame.empty:
        return pd.DataFrame()
    keep = pd.Series(True, index=frame.index)
    for k, v in match.items():
        if k == "level_pct" and (v is None or k not in frame.columns):
            continue
        keep &= frame[k] == v
    return frame[keep]


def _one(frame: pd.DataFrame) -> dict | None:
    return None if frame.empty else frame.iloc[0].to_dict()


def gain_verdict(tables: dict[str, pd.DataFrame], metric: str, gain: float, gains: Sequence[float],
                 level: float | None, t_end_s: float) -> dict:
    """The numbers and sentences of one (level, gain) against W/O."""
    unit = metric_info.unit_of(metric)
    sign = metric_info.better_sign(metric)
    w = metric_info.feedback_label(gain, gains)
    paired = _one(_rows(tables.get("paired"), gain=gain, metric=metric, level_pct=level)) or {}
    marg_w = _one(_rows(tables.get("marginal"), gain=gain, metric=metric, level_pct=level)) or {}
    marg_0 = _one(_rows(tables.get("marginal"), gain=0.0, metric=metric, level_pct=level)) or {}
    qd = _rows(tables.get("quantile_diff"), gain=gain, metric=metric, level_pct=level)
    wb = _rows(tables.get("worse_by"), gain=gain, metric=metric, level_pct=level)
    comp = _rows(tables.get("compliance"), level_pct=level)

    quantiles = {}
    for _, r in qd.iterrows():
        quantiles[str(r["quantile"])] = {"estimate": _num(r["q_diff"]), "ci_low": _num(r["q_diff_boot_ci_low"]),
                                         "ci_high": _num(r["q_diff_boot_ci_high"]), "gain_value": _num(r["q_gain"]),
                                         "baseline_value": _num(r["q_baseline"]), "censored": bool(r["censored"])}
    mean = {"estimate": _num(paired.get("mean_diff")), "ci_low": _num(paired.get("mean_diff_t_ci_low")),
            "ci_high": _num(paired.get("mean_diff_t_ci_high")), "ci_method": "t"}
    mean_class = classify(mean["ci_low"], mean["ci_high"], sign)
    p95 = quantiles.get("p95", {})
    tail_class = classify(p95.get("ci_low"), p95.get("ci_high"), sign)
    worse = [{"threshold": _num(r["threshold"]), "p_worse": _num(r["p_worse"]), "n_worse": int(r["n_worse"]),
              "ci_low": _num(r["p_worse_wilson_ci_low"]), "ci_high": _num(r["p_worse_wilson_ci_high"]),
              "worst_diff": _num(r["worst_diff"])} for _, r in wb.iterrows()]
    compliance = []
    for req in dict.fromkeys(comp["requirement"]) if not comp.empty else []:
        by = {float(r["gain"]): r for _, r in comp[comp["requirement"] == req].iterrows()}
        if gain in by and 0.0 in by:
            compliance.append({"requirement": req, "gain": {k: _num(by[gain][c]) for k, c in
                                                            (("p", "probability"), ("ci_low", "cp_ci_low"),
                                                             ("ci_high", "cp_ci_high"))},
                               "baseline": {k: _num(by[0.0][c]) for k, c in
                                            (("p", "probability"), ("ci_low", "cp_ci_low"),
                                             ("ci_high", "cp_ci_high"))}})
    out = {"gain": gain, "feedback": w, "level_pct": level, "metric": metric, "unit": unit,
           "mean_diff": mean, "mean": mean_class, "tail": tail_class, "conclusion": mean_tail_phrase(mean_class, tail_class),
           "win_rate": {"estimate": _num(paired.get("win_rate")), "ci_low": _num(paired.get("win_wilson_ci_low")),
                        "ci_high": _num(paired.get("win_wilson_ci_high")), "n_pairs": _num(paired.get("n_pairs"))},
           "quantile_diffs": quantiles, "worse_by": worse,
           "wilks_95_95": {"gain": _num(marg_w.get("tolerance_upper")), "baseline": _num(marg_0.get("tolerance_upper"))},
           "max": {"gain": _num(marg_w.get("max")), "baseline": _num(marg_0.get("max"))},
           "unsettled": {"gain": _num(marg_w.get("n_nan")), "baseline": _num(marg_0.get("n_nan"))},
           "compliance": compliance}
    out["sentences"] = _sentences(out, t_end_s)
    return out


def _sentences(v: dict, t_end_s: float) -> list[str]:
    unit, w, metric = v["unit"], v["feedback"], v["metric"]
    where = f" at ±{v['level_pct']:g} %" if v["level_pct"] is not None else ""
    compared = "|" + metric + "|" if metric_info.direction(metric) == "abs_min" else metric
    worse_word = "slower" if unit == "s" else "worse"
    m = v["mean_diff"]
    s = [f"{w} against W/O{where}, {compared}: {v['conclusion']}."]
    win = v["win_rate"]
    s.append(f"Mean paired difference {w} − W/O {_f(m['estimate'], unit, True)} (95 % t CI "
             f"{_f(m['ci_low'], unit, True)} to {_f(m['ci_high'], unit, True)}); {w} is better in "
             f"{_pct(win['estimate'])} of {int(win['n_pairs'] or 0):,} pairs (Wilson 95 % CI {_pct(win['ci_low'])}"
             f"–{_pct(win['ci_high'])}).")
    q = v["quantile_diffs"]
    if q:
        parts = [f"{k} {_f(d['estimate'], unit, True)} ({_f(d['ci_low'], unit, True)} to {_f(d['ci_high'], unit, True)})"
                 + (" [censored: a bound]" if d["censored"] else "") for k, d in q.items()]
        p95 = q.get("p95")
        s.append(f"Paired quantile differences {w} − W/O (95 % paired bootstrap CI): " + ", ".join(parts)
                 + (f"; the p95 is {_f(p95['gain_value'], unit)} with feedback against {_f(p95['baseline_value'], unit)}"
                    " without." if p95 else "."))
    if v["worse_by"]:
        parts = [f"by more than {_f(r['threshold'], unit)} in {_pct(r['p_worse'])} of pairs "
                 f"(95 % CI {_pct(r['ci_low'])}–{_pct(r['ci_high'])})" for r in v["worse_by"]]
        worst = v["worse_by"][0]["worst_diff"]
        s.append(f"{w} is {worse_word} than W/O on the same sample " + " and ".join(parts)
                 + (f"; the worst pair is {_f(worst, unit, True)}." if worst is not None else "."))
    wk, mx = v["wilks_95_95"], v["max"]
    s.append(f"Wilks 95/95 upper bound: {w} {_f(wk['gain'], unit)}, W/O {_f(wk['baseline'], unit)}; "
             f"maximum {w} {_f(mx['gain'], unit)}, W/O {_f(mx['baseline'], unit)}.")
    uns = v["unsettled"]
    info = metric_info.info(metric)
    if info is not None and info.censored_at_horizon and ((uns["gain"] or 0) or (uns["baseline"] or 0)):
        s.append(f"Runs without a value (unsettled before t_end = {t_end_s:g} s): {w} {int(uns['gain'] or 0)}, "
                 f"W/O {int(uns['baseline'] or 0)}; counted as {t_end_s:g} s in the quantile differences and the "
                 "worse-by shares, left out of the mean.")
    for c in v["compliance"]:
        g, b = c["gain"], c["baseline"]
        if None in (g["ci_low"], b["ci_low"]):
            rel = "not comparable"
        elif g["ci_low"] > b["ci_high"]:
            rel = f"{w} complies more often"
        elif g["ci_high"] < b["ci_low"]:
            rel = f"{w} complies less often"
        else:
            rel = "the Clopper-Pearson intervals overlap"
        s.append(f"Requirement {c['requirement']}: {w} {_pct(g['p'])} ({_pct(g['ci_low'])}–{_pct(g['ci_high'])}), "
                 f"W/O {_pct(b['p'])} ({_pct(b['ci_low'])}–{_pct(b['ci_high'])}): {rel}.")
    return s


def level_claim(entries: list[dict], gain: float, sign: float) -> dict | None:
    """The paper's "little benefit below 5 %, much near 25 %" for one gain, on the mean and the p95."""
    rows = sorted((e for e in entries if e["gain"] == gain and e["level_pct"] is not None),
                  key=lambda e: e["level_pct"])
    low = [e for e in rows if e["level_pct"] < CLAIM_LOW_BELOW_PCT]
    if not rows or not low:
        return None
    high = min(rows, key=lambda e: abs(e["level_pct"] - CLAIM_HIGH_NEAR_PCT))
    if high["level_pct"] < CLAIM_LOW_BELOW_PCT:
        return None
    out: dict[str, Any] = {"gain": gain, "feedback": high["feedback"], "high_level_pct": high["level_pct"],
                           "low_levels_pct": [e["level_pct"] for e in low], "little_share": LITTLE_SHARE}
    for key, get in (("mean", lambda e: e["mean_diff"]), ("p95", lambda e: e["quantile_diffs"].get("p95", {}))):
        hi = get(high)
        benefit_high = None if hi.get("estimate") is None else sign * -hi["estimate"]
        significant = classify(hi.get("ci_low"), hi.get("ci_high"), sign) == "better"
        lows = [None if get(e).get("estimate") is None else sign * -get(e)["estimate"] for e in low]
        little = benefit_high is not None and all(b is not None and b < LITTLE_SHARE * benefit_high for b in lows)
        out[key] = {"benefit_high": benefit_high, "benefit_low": lows, "significant_high": significant,
                    "little_low": little, "holds": bool(significant and little)}
    return out


def _claim_sentence(c: dict, unit: str) -> str:
    def part(key: str, name: str) -> str:
        d = c[key]
        lows = ", ".join(f"{_f(b, unit, True)} at ±{lv:g} %" for b, lv in zip(d["benefit_low"], c["low_levels_pct"]))
        reason = ("" if d["holds"] else
                  " (no significant benefit near 25 %)" if not d["significant_high"] else
                  f" (the benefit below {CLAIM_LOW_BELOW_PCT:g} % is not under {LITTLE_SHARE:g} of it)")
        return (f"{'holds' if d['holds'] else 'does not hold'} {name}{reason}: benefit "
                f"{_f(d['benefit_high'], unit, True)} at ±{c['high_level_pct']:g} % against {lows}")
    return (f"The paper's claim for {c['feedback']} (little benefit below {CLAIM_LOW_BELOW_PCT:g} %, much near "
            f"{CLAIM_HIGH_NEAR_PCT:g} %; benefit = W/O minus W) {part('mean', 'in the mean')}; it "
            f"{part('p95', 'in the tail (p95)')}.")


def build_verdict(tables: dict[str, pd.DataFrame], *, metric: str, gains: Sequence[float],
                  levels: Sequence[float] | None, t_end_s: float, impulse_note: str | None = None) -> dict:
    """The verdict of a campaign from its summary tables (keyed by kind, as written by jobs.run)."""
    others = [g for g in gains if g != 0]
    entries = [gain_verdict(tables, metric, g, gains, lv, t_end_s)
               for lv in (levels if levels is not None else [None]) for g in others]
    sentences = [s for e in entries for s in e["sentences"]]
    claims = []
    if levels is not None:
        for g in others:
            c = level_claim(entries, g, metric_info.better_sign(metric))
            if c is not None:
                claims.append(c)
                sentences.append(_claim_sentence(c, metric_info.unit_of(metric)))
    if not others:
        sentences.append("Only W/O (K_s = 0) was run: there is nothing to compare.")
    if impulse_note:
        sentences.append(impulse_note)
    return {"metric": metric, "unit": metric_info.unit_of(metric), "sentences": sentences, "gains": entries,
            "level_claim": claims or None, "impulse_note": impulse_note}
