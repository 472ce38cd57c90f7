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
"""

from __future__ import annotations

import json
import os
from importlib import metadata
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

PARTS = "parts"
ROW_GROUP_ROWS = 65536


def package_version() -> str:
    try:
        return metadata.version("gimbal-mc")
    except metadata.PackageNotFoundError:  # running from a source tree
        return "0+unknown"


def file_metadata(spec_json: str, preset: str) -> dict[bytes, bytes]:
    return {b"gimbal_mc.spec": spec_json.encode(), b"gimbal_mc.version": package_version().encode(),
            b"gimbal_mc.preset": preset.encode()}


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
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **meta})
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
            schema = part.schema.with_metadata(meta)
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


def read_spec_json(out: Path) -> str | None:
    path = out / "spec.json"
    return path.read_text() if path.exists() else None


def write_spec_json(out: Path, spec_json: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "spec.json.tmp"
    tmp.write_text(spec_json)
    os.replace(tmp, out / "spec.json")


def canonical_json(data: dict) -> str:
    return json.dumps(data, sort_keys=True, indent=2, allow_nan=False) + "\n"
