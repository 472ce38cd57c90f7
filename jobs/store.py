"""Campaign results on disk: chunk files written atomically, merged into Parquet.

Layout of a campaign directory:

    spec.json                 the campaign spec, canonical JSON
    parts/runs-0000002000-0000004000.parquet
                              one file per completed chunk of samples [start, stop) (written
                              to a temporary name, then renamed: whole or absent)
    runs.parquet              all chunks, merged in sample order once the run completes
    summary.parquet, sensitivity.parquet

Nothing here depends on the chunk size: the merged file is written in fixed-size row
groups with metadata that holds only the spec, the package version and the preset, so
the same campaign gives the same bytes however it was chunked, threaded or resumed.
Every file also carries the provenance of its model (:func:`file_metadata`: every nominal
parameter and option, the preset's sha256, the git commit, the seed) and, per column, its
unit and description (Arrow field metadata, :func:`annotate`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from gimbal_mc.jobs.jsonable import to_jsonable

PARTS = "parts"
ROW_GROUP_ROWS = 65536


def package_version() -> str:
    try:
        return metadata.version("gimbal-mc")
    except metadata.PackageNotFoundError:  # running from a source tree
        return "0+unknown"


def preset_sha256(preset: str) -> str:
    """sha256 of the preset's TOML file as shipped (the preset is recalibrated within a version)."""
    from importlib import resources

    from gimbal_mc.engine.params import canonical_preset

    data = resources.files("gimbal_mc.engine.presets").joinpath(f"{canonical_preset(preset)}.toml").read_bytes()
    return hashlib.sha256(data).hexdigest()


@functools.cache
def git_commit() -> str | None:
    """The commit of the source checkout this package runs from, or None (an installed wheel, no
    .git, anything unreadable). Read from .git itself, not by running git: it never fails.
    Cached: one process writes one commit into every file, whoever commits meanwhile."""
    try:
        git = Path(__file__).resolve().parent.parent / ".git"
        if git.is_file():  # a worktree: "gitdir: PATH"
            git = (git.parent / git.read_text().split(":", 1)[1].strip()).resolve()
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref:"):
            return head if len(head) == 40 else None
        ref = head.split(":", 1)[1].strip()
        for root in (git, _common_dir(git)):
            path = root / ref
            if path.is_file():
                return path.read_text().strip()
            packed = root / "packed-refs"
            if packed.is_file():
                for line in packed.read_text().splitlines():
                    if line.endswith(" " + ref):
                        return line.split(" ", 1)[0]
    except (OSError, IndexError, UnicodeDecodeError):
        return None
    return None


def _common_dir(git: Path) -> Path:
    common = git / "commondir"
    return (git / common.read_text().strip()).resolve() if common.is_file() else git


def parameters_json(spec: Any) -> str:
    """Every nominal parameter value (the preset's) and every simulation option actually used
    (SimOptions, defaults included; infinity as null), as canonical JSON."""
    import dataclasses

    options = {k: to_jsonable(v) for k, v in dataclasses.asdict(spec.sim_options()).items()}
    return json.dumps({"nominal": {k: float(v) for k, v in spec.nominal().items()}, "options": options},
                      sort_keys=True, allow_nan=False)


def file_metadata(spec_json: str, preset: str, spec: Any = None) -> dict[bytes, bytes]:
    """The Parquet file metadata of every result file: the spec, the version, the preset and its
    sha256, the git commit (empty when none), the seed and, given the spec, every nominal
    parameter and option (:func:`parameters_json`)."""
    meta = {"gimbal_mc.spec": spec_json, "gimbal_mc.version": package_version(), "gimbal_mc.preset": preset,
            "gimbal_mc.preset_sha256": preset_sha256(preset), "gimbal_mc.git_commit": git_commit() or ""}
    if spec is not None:
        meta["gimbal_mc.seed"] = str(spec.seed)
        meta["gimbal_mc.parameters"] = parameters_json(spec)
    return {k.encode(): v.encode() for k, v in meta.items()}


def annotate(schema: pa.Schema) -> pa.Schema:
    """``schema`` with field metadata ``unit`` and ``description`` on every column (jobs.metric_info);
    a statistic's unit is that of its row's metric ("unit of metric")."""
    from gimbal_mc.jobs.metric_info import column_info

    fields = []
    for f in schema:
        unit, desc = column_info(f.name)
        if not unit and not desc:  # a column no table declares: say so rather than guess a unit
            desc = "undeclared column"
        fields.append(f.with_metadata({**(f.metadata or {}), b"unit": unit.encode(), b"description": desc.encode()}))
    return pa.schema(fields, metadata=schema.metadata)


Segment = tuple[int, int]


def part_path(out: Path, segment: Segment) -> Path:
    start, stop = segment
    return out / PARTS / f"runs-{start:010d}-{stop:010d}.parquet"


def completed_segments(out: Path) -> set[Segment]:
    """Sample ranges whose part file exists (written atomically, so present means complete)."""
    folder = out / PARTS
    if not folder.is_dir():
        return set()
    found = set()
    for p in folder.glob("runs-*.parquet"):
        _, start, stop = p.stem.split("-")
        found.add((int(start), int(stop)))
    return found


def write_atomic(table: pa.Table, path: Path, meta: dict[bytes, bytes]) -> None:
    """Write ``table`` to ``path`` so that a crash leaves either the old state or the whole file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    table = table.cast(annotate(table.schema.with_metadata({**(table.schema.metadata or {}), **meta})))
    pq.write_table(table, tmp, row_group_size=ROW_GROUP_ROWS, compression="zstd")
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_part(out: Path, segment: Segment, frame: pd.DataFrame, meta: dict[bytes, bytes]) -> None:
    write_atomic(pa.Table.from_pandas(frame, preserve_index=False), part_path(out, segment), meta)


def iter_parts(out: Path, segments: Iterable[Segment], columns: list[str] | None = None) -> Iterator[pa.Table]:
    for seg in sorted(segments):
        yield pq.read_table(part_path(out, seg), columns=columns)


def merge_parts(out: Path, segments: Iterable[Segment], dest: Path, meta: dict[bytes, bytes]) -> int:
    """Stream the part files, in sample order, into ``dest`` in fixed-size row groups.

    Memory is one row group plus one part; returns the number of rows.
    """
    tmp = dest.with_name(dest.name + ".tmp")
    writer = None
    pending: list[pa.Table] = []
    pending_rows = 0
    total = 0

    def flush(final: bool) -> None:
        nonlocal pending, pending_rows, writer
        if not pending:
            return
        buf = pa.concat_tables(pending)
        start = 0
        while buf.num_rows - start >= ROW_GROUP_ROWS or (final and start < buf.num_rows):
            group = buf.slice(start, ROW_GROUP_ROWS)
            writer.write_table(group, row_group_size=ROW_GROUP_ROWS)
            start += group.num_rows
        rest = buf.slice(start)
        pending = [rest] if rest.num_rows else []
        pending_rows = rest.num_rows

    for part in iter_parts(out, segments):
        part = part.replace_schema_metadata(None)
        if writer is None:
            schema = annotate(part.schema.with_metadata(meta))
            writer = pq.ParquetWriter(tmp, schema, compression="zstd")
        pending.append(part.cast(writer.schema.remove_metadata()))
        pending_rows += part.num_rows
        total += part.num_rows
        if pending_rows >= ROW_GROUP_ROWS:
            flush(final=False)
    if writer is None:
        raise ValueError("no completed chunks to merge")
    flush(final=True)
    writer.close()
    os.replace(tmp, dest)
    return total


def read_runs(path: Path) -> pd.DataFrame:
    """runs.parquet as a DataFrame, lean: numeric columns filled row group by row group
    into preallocated arrays, strings (status, case) read as categories, so a
    million-sample table costs its numbers and one row group, not two full copies."""
    pf = pq.ParquetFile(path)
    n = pf.metadata.num_rows
    schema = pf.schema_arrow
    strings = [f.name for f in schema if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)]
    numeric = [f for f in schema if f.name not in strings]
    data = {f.name: np.empty(n, dtype=f.type.to_pandas_dtype()) for f in numeric}
    offset = 0
    for i in range(pf.num_row_groups):
        group = pf.read_row_group(i, columns=list(data))
        for name, arr in data.items():
            arr[offset:offset + group.num_rows] = group.column(name).to_numpy()
        offset += group.num_rows
    for name in strings:
        data[name] = pq.read_table(path, columns=[name], read_dictionary=[name]).column(name).to_pandas()
    return pd.DataFrame({name: data[name] for name in schema.names}, copy=False)


SUMMARY_KINDS = ("marginal", "paired", "quantile_diff", "worse_by", "compliance", "prediction_error")


def read_summaries(out: Path) -> dict[str, pd.DataFrame]:
    """The tidy summaries of a finished campaign, by kind: DIR/summary_<kind>.parquet that exist."""
    return {k: pd.read_parquet(Path(out) / f"summary_{k}.parquet") for k in SUMMARY_KINDS
            if (Path(out) / f"summary_{k}.parquet").exists()}


def read_verdict(out: Path) -> dict | None:
    """DIR/verdict.json, or None (a campaign finished before verdicts were written)."""
    path = Path(out) / "verdict.json"
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None


def read_spec_json(out: Path) -> str | None:
    path = out / "spec.json"
    return path.read_text() if path.exists() else None


def write_spec_json(out: Path, spec_json: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "spec.json.tmp"
    tmp.write_text(spec_json)
    os.replace(tmp, out / "spec.json")


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def canonical_json(data: dict) -> str:
    return json.dumps(data, sort_keys=True, indent=2, allow_nan=False) + "\n"
