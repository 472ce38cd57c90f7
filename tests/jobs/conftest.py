"""Shared by the campaign tests: a test module's ``SPEC`` (a spec mapping) and ``FILES`` (the
result files it compares) become the fixtures ``spec`` and ``contents``.

``spec(**changes)`` is ``CampaignSpec.from_mapping({**SPEC, **changes})``; ``contents(out)`` is
``{name: bytes}`` of the module's FILES in the campaign directory ``out``, for bitwise comparisons.
Module scope, so that module-scoped fixtures (one reference run per module) can use them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import pytest

from gimbal_mc.jobs.spec import CampaignSpec


@pytest.fixture(scope="module")
def spec(request) -> Callable[..., CampaignSpec]:
    base = request.module.SPEC

    def make(**changes) -> CampaignSpec:
        return CampaignSpec.from_mapping({**base, **changes})

    return make


@pytest.fixture(scope="module")
def contents(request) -> Callable[[Path], dict[str, bytes]]:
    names = request.module.FILES

    def read(out: Path) -> dict[str, bytes]:
        return {name: (Path(out) / name).read_bytes() for name in names}

    return read
