"""Every Numba setting of the project, in one place.

- ``cache=True``: compiled kernels persist in ``__pycache__`` so a new process (a CLI
  call, a Dask worker) pays compilation once per machine, not once per process.
- ``fastmath=False``: results must be bitwise identical whatever the batch size, the
  chunking and the thread count; fast-math lets LLVM reassociate and vectorise
  differently for different loop shapes, which breaks that.
- Reference counting: a jitted function increments and decrements the count of every
  array it receives or views (atomic operations, ~20 cycles each), and Numba's pruning
  pass cannot remove them across calls. With a dozen array arguments per helper and
  several helper calls per step, that was two thirds of a step (measured: ~600 of
  ~900 ns at n = 5). The per-step helpers only index arrays their caller owns, so
  they are compiled without the runtime (:func:`borrow`, :func:`inline`), as Numba
  compiles its own inner loops (e.g. ``numba/misc/mergesort.py``); only the functions
  that allocate (:func:`njit`, :func:`pjit`) keep it. A borrowing function that tried
  to allocate (even a slice assignment that may need a temporary) fails to compile.
- ``parallel``: only the batch kernel's outer loop over samples is a ``prange``;
  each sample is integrated independently, so thread scheduling cannot change a bit.
"""

from __future__ import annotations

import numba

CACHE = True
FASTMATH = False


def _options(**kw):
    opts = dict(cache=CACHE, fastmath=FASTMATH, nogil=True, error_model="numpy")
    opts.update(kw)
    return opts


def njit(fn=None, **kw):
    """Serial, cached, no fast-math; may allocate arrays (runtime on)."""
    if fn is None:
        return lambda f: numba.njit(**_options(**kw))(f)
    return numba.njit(**_options(**kw))(fn)


def borrow(fn):
    """A helper that only reads and writes arrays it is given: no reference counting.

    It may not allocate, create a view it keeps, or return an array.
    """
    return numba.njit(**_options(_nrt=False))(fn)


def inline(fn):
    """A small per-step helper: :func:`borrow`, and always inlined by LLVM into its
    caller, so a call costs no argument passing (an array argument is seven words)."""
    return numba.njit(**_options(_nrt=False, forceinline=True))(fn)


def pjit(fn):
    """Parallel batch kernel (outer ``prange`` over samples)."""
    return numba.njit(**_options(parallel=True))(fn)


prange = numba.prange


def set_threads(n: int | None) -> None:
    """Use ``n`` threads for the batch kernel (None: all cores)."""
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS if n is None else int(n))
