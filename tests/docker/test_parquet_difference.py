"""buildah_image.parquet_difference, the comparison test_image.py makes between the
image's result files and the host's: it lets through a different git commit in the
footer (the one thing that depends on where the package runs) and nothing else. Needs
no image: files written by jobs.store, as the service and gimbal-mc run write them."""

from __future__ import annotations

import pyarrow as pa
import pytest

import buildah_image as bi
from gimbal_mc.jobs import store
from gimbal_mc.jobs.run import simulate_chunk, spec_json
from gimbal_mc.jobs.spec import CampaignSpec

SPEC = CampaignSpec.from_mapping({"name": "pq", "seed": 2, "n_samples": 6, "t_end_s": 10.0,
                                  "dispersions": {"T_C": {"kind": "uniform", "pct": 25}}})


@pytest.fixture(scope="module")
def rows():
    return pa.Table.from_pandas(simulate_chunk(SPEC, 0, 6), preserve_index=False)


def _file(tmp_path, rows: pa.Table, name: str, **changes: str) -> bytes:
    meta = store.file_metadata(spec_json(SPEC), SPEC.preset, SPEC)
    meta.update({f"gimbal_mc.{k}".encode(): v.encode() for k, v in changes.items()})
    path = tmp_path / f"{name}.parquet"
    store.write_atomic(rows, path, meta)
    return path.read_bytes()


def test_the_same_file_twice_is_the_same_bytes(tmp_path, rows):
    assert bi.parquet_difference(_file(tmp_path, rows, "a"), _file(tmp_path, rows, "b")) is None


def test_another_git_commit_is_the_only_difference_let_through(tmp_path, rows):
    host = _file(tmp_path, rows, "host", git_commit="4f11b3a542ec38c2d87b1691ba308569a0cd3749")
    image = _file(tmp_path, rows, "image", git_commit="")
    assert image != host
    assert bi.parquet_difference(image, host) == {
        b"gimbal_mc.git_commit": (b"", b"4f11b3a542ec38c2d87b1691ba308569a0cd3749")}
    with pytest.raises(AssertionError, match="metadata differs beyond"):
        bi.parquet_difference(_file(tmp_path, rows, "seed", git_commit="", seed="3"), host)


def test_one_changed_bit_of_data_is_refused(tmp_path, rows):
    col = rows.column_names.index("overshoot_pct")
    values = rows.column(col).to_numpy().copy()
    values.view("uint64")[3] ^= 1  # the last bit of one sample's mantissa
    assert values[3] != rows.column(col).to_numpy()[3]
    changed = rows.set_column(col, rows.field(col), pa.array(values))
    with pytest.raises(AssertionError, match="data pages differ"):
        bi.parquet_difference(_file(tmp_path, changed, "changed"), _file(tmp_path, rows, "rows"))
