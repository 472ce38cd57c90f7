"""Plain JSON values from what campaigns produce (numpy scalars, NaN, pandas NA), shared by
the CLI's --json output, the REST routes and the Parquet metadata."""

from __future__ import annotations

import math
from typing import Any


def to_jsonable(value: Any) -> Any:
    """Plain JSON types; NaN, infinities and pandas NA become null (JSON has neither)."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if value is None or isinstance(value, (bool, str)):
        return value
    if not isinstance(value, (int, float)) and hasattr(value, "item"):  # numpy scalar
        value = value.item()
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    import pandas as pd

    if value is pd.NA:
        return None
    return str(value)
