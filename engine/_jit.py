"""Every Numba setting of the project, in one place.

- ``cache=True``: compiled kernels persist in ``__pycache__`` so a new process (a CLI
  call, a Dask worker) pays compilation once per machine, not once per process.
- ``fastmath=False``: results must be bitwise identical whatever the batch size, the
  chunking and the thread count; fast-math lets LLVM reassociate and vectorise
  differently for different loop shapes, which breaks that.
- ``inline``: hot per-step helpers are inlined at IR level (see :func:`inline`);
  out-of-line calls with array arguments were most of a step's cost.
- ``parallel``: only the batch kernel's outer loop over samples is a ``prange``;
  each sample is integrated independently, so thread scheduling cannot change a bit.
"""

from __future__ import annotations

import numba

CACHE = True
FASTMATH = False


def njit(fn=None, **kw):
    """Serial, cached, no fast-math (inner functions are inlined by LLVM as usual)."""
    opts = dict(cache=CACHE, fastmath=FASTMATH, nogil=True, error_model="numpy")
    opts.update(kw)
    if fn is None:
        return lambda f: numba.njit(**opts)(f)
    return numba.njit(**opts)(fn)


def inline(fn):
    """Small hot helpers: inlined into the caller at Numba-IR level, so a call passes no
    array structures and the views it would create cost no reference counting."""
    return numba.njit(cache=CACHE, fastmath=FASTMATH, nogil=True, error_model="numpy")(fn)


def pjit(fn):
    """Parallel batch kernel (outer ``prange`` over samples)."""
    return numba.njit(cache=CACHE, fastmath=FASTMATH, nogil=True, parallel=True, error_model="numpy")(fn)


prange = numba.prange


def set_threads(n: int | None) -> None:
    """Use ``n`` threads for the batch kernel (None: all cores)."""
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS if n is None else int(n))
