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


def _fake_cache(base, digest, mtime):
    path = base / f"gimbal_mc-{digest}"
    path.mkdir(parents=True)
    (path / "kernel.nbi").write_bytes(b"x")
    os.utime(path, (mtime, mtime))
    return path


def test_a_new_digest_prunes_all_but_the_most_recent_other_caches(tmp_path):
    """Checked to fail with the pruning removed (all five stay) and with the sort reversed
    (the two oldest stay)."""
    base = tmp_path / "cache"
    old = [_fake_cache(base, f"{i:016x}", 1_000_000 + 1000 * i) for i in range(5)]
    keep_me = base / "notes"  # not a derived folder: never touched
    keep_me.mkdir()
    (base / "gimbal_mc-readme.txt").write_text("not derived either")
    current = base / "gimbal_mc-ffffffffffffffff"
    removed = _jit.prune_caches(str(current), keep=2)
    assert sorted(removed) == sorted(str(p) for p in old[:3])
    assert [p.exists() for p in old] == [False, False, False, True, True]
    assert keep_me.is_dir() and (base / "gimbal_mc-readme.txt").is_file()
    assert _jit.prune_caches(str(current), keep=2) == []  # nothing more to remove
    assert _jit.prune_caches(str(tmp_path / "absent" / "gimbal_mc-ffffffffffffffff")) == []


def test_a_process_of_new_sources_prunes_its_base_and_keeps_its_own_folder(tmp_path):
    """The import does it: a child with NUMBA_CACHE_DIR at a base holding stale digests
    removes all but KEEP_OTHER_CACHES of them; one that reuses its folder removes none."""
    base = tmp_path / "user-cache"
    stale = [_fake_cache(base, f"{i:016x}", 1_000_000 + 1000 * i) for i in range(4)]
    env = dict(os.environ)
    env[_jit.CACHE_ENV] = str(base)
    own = _child_cache_path(env)
    assert own == str(base / f"gimbal_mc-{_jit.source_digest()}")
    assert sum(p.exists() for p in stale) == _jit.KEEP_OTHER_CACHES
    assert stale[-1].exists() and not stale[0].exists()
    os.makedirs(own, exist_ok=True)
    extra = _fake_cache(base, "00000000000000aa", 1_000)
    assert _child_cache_path(env) == own
    assert extra.exists()  # the folder existed: no pruning on a reused digest
