"""Every Numba setting of the project, in one place.

- ``cache=True``: compiled kernels persist (in ``engine/__pycache__/gimbal_mc-<digest>``, or
  under ``NUMBA_CACHE_DIR`` where it is set; :func:`cache_dir`) so a new process (a CLI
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
- The cache's folder is named by a digest of every engine source (:func:`cache_dir`).
  Numba keys a cached function by its own file's time stamp only, while a kernel in one
  module compiles in the helpers and constants of the others: the jets of
  engine/closed_loop.py carry engine/integrate.py's stepping helpers. A change to
  integrate.py alone left closed_loop.py's cached machine code valid to Numba and stale in
  fact (seen 2026-12-24: ``SUBSTEPS`` changed in integrate.py, and seven float-against-jet
  tests failed until ``__pycache__`` was removed). The same happens to an installation
  upgraded in place, whose old cache files pip leaves behind. With the digest in the folder
  name, any change to any engine source starts a new cache. Starting one removes the
  other digests' folders beside it but the KEEP_OTHER_CACHES most recently used
  (:func:`prune_caches`): each holds 30-45 MB of machine code, and a checkout under
  development made a new one with every edit (283 MB in 16 folders, seen 2026-12-25).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil

import numba
import numba.core.config

CACHE = True
FASTMATH = False

ENGINE_DIR = os.path.dirname(os.path.abspath(__file__))
#: the environment variable Numba reads its cache folder from (set to cache_dir's)
CACHE_ENV = "NUMBA_CACHE_DIR"
#: the name of a folder cache_dir derived (a worker process inherits it in NUMBA_CACHE_DIR)
_DERIVED = re.compile(r"gimbal_mc-[0-9a-f]{16}")


def source_digest(folder: str = ENGINE_DIR) -> str:
    """16 hex digits of SHA-256 over the names and bytes of every ``.py`` file in ``folder``."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(folder)):
        if name.endswith(".py"):
            h.update(name.encode() + b"\0")
            with open(os.path.join(folder, name), "rb") as f:
                h.update(f.read() + b"\0")
    return h.hexdigest()[:16]


def cache_dir(base: str | None, digest: str) -> str:
    """The kernels' cache folder: ``gimbal_mc-<digest>`` under ``base`` (the user's
    NUMBA_CACHE_DIR; None: the engine's ``__pycache__`` where it is writable, else the
    user's cache home)."""
    leaf = f"gimbal_mc-{digest}"
    if base:
        return os.path.join(base, leaf)
    in_tree = os.path.join(ENGINE_DIR, "__pycache__")
    if os.access(ENGINE_DIR, os.W_OK):
        os.makedirs(in_tree, exist_ok=True)
    if os.access(in_tree, os.W_OK):
        return os.path.join(in_tree, leaf)
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(home, "gimbal_mc", leaf)


def user_base(environ=os.environ) -> str | None:
    """The cache base: NUMBA_CACHE_DIR as the user set it, or, where it holds a folder
    cache_dir derived (inherited from a parent process, whose sources may differ from this
    process's), that folder's parent."""
    current = environ.get(CACHE_ENV) or None
    if current and _DERIVED.fullmatch(os.path.basename(os.path.normpath(current))):
        return os.path.dirname(os.path.normpath(current))
    return current


#: how many other digests' cache folders a base keeps beside the current one, the most
#: recently used: a process of another checkout or version sharing the base (a user's
#: NUMBA_CACHE_DIR) keeps its kernels unless more than this many others came since
KEEP_OTHER_CACHES = 2


def prune_caches(current: str, keep: int = KEEP_OTHER_CACHES) -> list[str]:
    """Remove the folders cache_dir derived beside ``current`` (same parent, named
    ``gimbal_mc-<digest>``) but the ``keep`` most recently modified; returns the paths
    removed. Other files and folders of the parent are left alone, and a folder that cannot
    be removed is skipped: a cache is never worth an error."""
    base = os.path.dirname(os.path.normpath(current))
    try:
        names = os.listdir(base)
    except OSError:
        return []
    others = []
    for name in names:
        path = os.path.join(base, name)
        if _DERIVED.fullmatch(name) and path != os.path.normpath(current):
            try:
                if os.path.isdir(path) and not os.path.islink(path):
                    others.append((os.stat(path).st_mtime, path))
            except OSError:
                continue
    others.sort(reverse=True)
    removed = []
    for _, path in others[keep:]:
        shutil.rmtree(path, ignore_errors=True)
        if not os.path.exists(path):
            removed.append(path)
    return removed


def _use_cache_dir() -> str:
    # set before any kernel below is decorated (each module of the engine imports this one
    # first), and in the environment too: the compiler reloads Numba's configuration from
    # it, and worker processes inherit it
    path = cache_dir(user_base(), source_digest())
    os.environ[CACHE_ENV] = path
    numba.core.config.reload_config()
    if os.path.isdir(path):
        try:
            os.utime(path)  # used now: the most recent to keep when another digest prunes
        except OSError:
            pass
    else:
        prune_caches(path)
    return path


CACHE_PATH = _use_cache_dir()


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
