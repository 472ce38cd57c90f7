"""Shared inputs of the engine's kernel-level tests."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest

from gimbal_mc.engine import _layout
from gimbal_mc.engine.kernel_inputs import extend_parameters, filter_codes, pack_options
from gimbal_mc.engine.params import PARAMETER_NAMES, SimOptions, load_preset


class Loop(NamedTuple):
    """A kernel's inputs: options, Parameters, packed options, filter codes (at least one
    entry), filter count, fed-back state (-1: none), state size, extended parameter row."""
    opts: SimOptions
    p: object
    cfg: np.ndarray
    codes: np.ndarray
    nf: int
    fb: int
    ny: int
    pe: np.ndarray


@pytest.fixture(params=[False, True], ids=["K_s=0", "fed_back"])
def default_loop(request):
    """The kernel's inputs (:class:`Loop`) for the default preset and options, with its
    fed-back filter at the preset's K_s or without it (K_s = 0)."""
    with_feedback = request.param
    opts = SimOptions()
    p = load_preset() if with_feedback else load_preset().replace(K_s=0.0)
    cfg = pack_options(opts)
    codes, fb_rel = filter_codes(opts)
    nf = len(codes) if with_feedback else 0
    return Loop(opts, p, cfg, codes[:nf] if nf else codes[:1], nf, _layout.N_BASE + fb_rel if with_feedback else -1,
                _layout.N_BASE + _layout.FILTER_STRIDE * nf,
                extend_parameters(np.array([getattr(p, n) for n in PARAMETER_NAMES], dtype=np.float64), cfg))
