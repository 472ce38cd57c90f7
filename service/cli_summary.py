"""``gimbal-mc summarize`` (and the end of ``gimbal-mc run``): the verdict, then the headline tables.

The tables fit the terminal: rich measures it (``COLUMNS`` when set), the metric names are
never cut (no-wrap columns sized to the longest name) and the numbers are short (4
significant digits); headers fold instead of being cut.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gimbal_mc.service.cli_common import _fmt

HEADLINE = ("settling_time_2pct_s", "settling_time_5pct_s", "overshoot_pct", "quadratic_cost")


def _num(v: Any) -> str:
    return _fmt(v, digits=4, nonfinite="n/a", bool_words=True)


def _table(title: str, frame, columns: list[tuple[str, str]], fixed: tuple[str, ...] = ("metric",)):
    """A rich Table of ``frame``'s ``columns`` [(column, header)]; the ``fixed`` columns never wrap."""
    from rich import box
    from rich.table import Table

    table = Table(title=title, box=box.SIMPLE_HEAD, padding=(0, 1), pad_edge=False, title_justify="left")
    for col, header in columns:
        if col in fixed:
            width = max([len(header)] + [len(str(x)) for x in frame[col]]) if len(frame) else len(header)
            table.add_column(header, no_wrap=True, min_width=width)
        else:
            table.add_column(header, justify="right", overflow="fold")
    for _, row in frame.iterrows():
        table.add_row(*(_num(row[c]) for c in (c for c, _ in columns)))
    return table


def summary_document(out: Path) -> dict:
    """What ``summarize --json`` prints: the verdict (per gain: the mean difference, the paired
    ``quantile_diffs`` p50..p99 {estimate, ci_low, ci_high}, ...) and the headline tables."""
    from gimbal_mc.jobs import store
    from gimbal_mc.jobs.jsonable import to_jsonable as _jsonable

    tables = store.read_summaries(out)
    doc: dict[str, Any] = {"verdict": store.read_verdict(out)}
    for kind, frame in tables.items():
        if "metric" in frame and kind in ("marginal", "paired"):
            frame = frame[frame["metric"].isin(HEADLINE)]
        doc[kind] = _jsonable(frame.astype(object).where(frame.notna(), None).to_dict("records"))
    return doc


def print_summary(out: Path, console=None) -> None:
    """The verdict's sentences, then the marginal, paired and tail tables of the headline metrics."""
    from rich.console import Console

    from gimbal_mc.jobs import store

    console = console or Console()
    tables = store.read_summaries(out)
    verdict = store.read_verdict(out)
    if verdict is not None:
        console.print(f"[bold]Verdict[/bold] ({verdict['metric']}; better/worse: the 95 % interval excludes 0)")
        for line in verdict["sentences"]:
            console.print(f"- {line}", highlight=False)
        console.print()
    level = [("level_pct", "level %")] if "level_pct" in tables["marginal"].columns else []
    marginal = tables["marginal"][tables["marginal"]["metric"].isin(HEADLINE)]
    console.print(_table(f"campaign {out.name}: per gain", marginal,
                         level + [("feedback", "fb"), ("metric", "metric"), ("n", "n"), ("mean", "mean"),
                                  ("p50", "p50"), ("p95", "p95"), ("max", "max"),
                                  ("tolerance_upper", "95/95")], fixed=("metric", "feedback")))
    paired = tables.get("paired")
    if paired is not None and not paired.empty:
        paired = paired[paired["metric"].isin(HEADLINE)]
        console.print(_table("paired W − W/O (negative = better; t CI)", paired,
                             level + [("feedback", "fb"), ("metric", "metric"), ("n_pairs", "pairs"),
                                      ("mean_diff", "mean diff"), ("mean_diff_t_ci_low", "CI low"),
                                      ("mean_diff_t_ci_high", "CI high"), ("win_rate", "win rate")],
                             fixed=("metric", "feedback")))
    qd = tables.get("quantile_diff")
    if qd is not None and not qd.empty and verdict is not None:
        qd = qd[qd["metric"] == verdict["metric"]]
        console.print(_table(f"the tail, paired: {verdict['metric']} quantiles (paired bootstrap CI)", qd,
                             level + [("feedback", "fb"), ("quantile", "q"), ("q_gain", "W"),
                                      ("q_baseline", "W/O"), ("q_diff", "W − W/O"),
                                      ("q_diff_boot_ci_low", "CI low"), ("q_diff_boot_ci_high", "CI high")],
                             fixed=("feedback", "quantile")))


def served_verdict(client, job_id: str) -> list[str]:
    """The verdict's sentences of a finished job on a server: from the metadata of its
    summary.parquet (``gimbal_mc.verdict``, jobs.run.write_statistics); [] when there is none."""
    import io
    import json

    import pyarrow.parquet as pq

    data = client.request("GET", f"/jobs/{job_id}/results/summary.parquet").content
    meta = pq.read_schema(io.BytesIO(data)).metadata or {}
    text = meta.get(b"gimbal_mc.verdict")
    return list(json.loads(text)["sentences"]) if text else []
