"""The kernels' cache is keyed by every engine source (engine/_jit.py, cache_dir)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numba.core.config

from gimbal_mc.engine import _jit, closed_loop, integrate


def test_the_digest_moves_with_any_byte_of_any_engine_source(tmp_path):
    for name in os.listdir(_jit.ENGINE_DIR):
        if name.endswith(".py"):
            shutil.copy(os.path.join(_jit.ENGINE_DIR, name), tmp_path / name)
    base = _jit.source_digest(str(tmp_path))
    assert base == _jit.source_digest()
    (tmp_path / "notes.txt").write_text("not a source")
    assert _jit.source_digest(str(tmp_path)) == base
    # one byte of the module whose helpers other modules' kernels compile in: the case a
    # cache keyed by each function's own file missed
    src = (tmp_path / "integrate.py").read_text()
    assert "\nSUBSTEPS = 4\n" in src
    (tmp_path / "integrate.py").write_text(src.replace("\nSUBSTEPS = 4\n", "\nSUBSTEPS = 5\n"))
    changed = _jit.source_digest(str(tmp_path))
    assert changed != base
    (tmp_path / "integrate.py").write_text(src)
    assert _jit.source_digest(str(tmp_path)) == base


def test_every_kernel_caches_under_the_digest_of_the_sources_it_was_built_from():
    leaf = f"gimbal_mc-{_jit.source_digest()}"
    assert os.path.basename(_jit.CACHE_PATH) == leaf
    assert numba.core.config.CACHE_DIR == os.environ[_jit.CACHE_ENV] == _jit.CACHE_PATH
    for kernel in (integrate.run_batch, closed_loop.run_jets):
        assert kernel._cache._cache_path.startswith(_jit.CACHE_PATH + os.sep), kernel._cache._cache_path


def test_a_users_cache_dir_is_the_base(tmp_path):
    d = "0123456789abcdef"
    assert _jit.cache_dir(str(tmp_path), d) == os.path.join(str(tmp_path), f"gimbal_mc-{d}")


def _child_cache_path(env):
    code = "from gimbal_mc.engine import _jit; print(_jit.CACHE_PATH)"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout.strip()


def test_a_child_process_uses_its_parents_folder_and_a_user_base_is_honoured(tmp_path):
    env = dict(os.environ)
    assert _child_cache_path(env) == _jit.CACHE_PATH  # inherited through NUMBA_CACHE_DIR, not nested
    env[_jit.CACHE_ENV] = str(tmp_path / "user-cache")
    assert _child_cache_path(env) == str(tmp_path / "user-cache" / f"gimbal_mc-{_jit.source_digest()}")


def test_a_child_of_other_sources_caches_beside_its_parents_folder_not_inside_it(tmp_path):
    """A parent whose engine sources differ (another checkout in the same process tree, a
    file edited since the parent started) exports its own derived folder; the child's folder
    is its own digest's beside it. Checked to fail with NUMBA_CACHE_DIR taken as the base
    as it is: the folders nested, gimbal_mc-<a>/gimbal_mc-<b>/... The environment is the
    service tests' (tests/service/servers.py: no GIMBAL_MC_ variable), where a base kept in
    a GIMBAL_MC_ variable was lost and the server compiled every kernel again."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIMBAL_MC_")}
    base = tmp_path / "base"
    env[_jit.CACHE_ENV] = str(base / "gimbal_mc-0123456789abcdef")
    assert _child_cache_path(env) == str(base / f"gimbal_mc-{_jit.source_digest()}")
    env[_jit.CACHE_ENV] = _jit.CACHE_PATH
    assert _child_cache_path(env) == _jit.CACHE_PATH
