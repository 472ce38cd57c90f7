"""The distribution installs one import package, gimbal_mc, and nothing else at top level.

PyPI has a package named ``service`` (and ``engine``/``jobs`` are common names): a wheel
that installed top-level ``engine``, ``jobs`` or ``service`` would overwrite another
distribution's files, and uninstalling it would delete them.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def _pip(python: Path | str, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(python), "-m", "pip", "--disable-pip-version-check", *args],
                          capture_output=True, text=True, cwd=cwd, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    # build from a copy: a build/ left in the checkout could put stale files in the wheel
    src = tmp_path_factory.mktemp("src") / "gimbal-mc"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".git", "build", "dist", "*.egg-info", "__pycache__", "results", "out", ".pytest_cache"))
    out = tmp_path_factory.mktemp("wheel")
    _pip(sys.executable, "wheel", "--no-deps", "-w", str(out), str(src))
    wheels = list(out.glob("gimbal_mc-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_the_wheel_has_one_top_level_package(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
    top = {n.split("/", 1)[0] for n in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert top - dist_info == {"gimbal_mc"}, sorted(top)
    # the three folders are mapped into it, with their data files
    for needed in ("gimbal_mc/engine/__init__.py", "gimbal_mc/jobs/run.py", "gimbal_mc/service/cli.py",
                   "gimbal_mc/service/routes/jobs.py", "gimbal_mc/engine/presets/paper-fit.toml", "gimbal_mc/engine/presets/ssf.toml",
                   "gimbal_mc/service/templates/jobs.html", "gimbal_mc/service/static/app.js",
                   "gimbal_mc/jobs/templates/report.html.j2", "gimbal_mc/examples/dispersion-25pct.toml"):
        assert needed in names, needed
    assert not any(n.startswith("gimbal_mc/") and "tests/" in n for n in names)
    with zipfile.ZipFile(wheel) as zf:
        entry_points = zf.read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "gimbal-mc = gimbal_mc.service.cli:main" in entry_points


def test_installing_beside_pypis_service_leaves_it_working(wheel, tmp_path):
    """The issue's acceptance case: PyPI's ``service`` installed first, then gimbal-mc, then
    gimbal-mc removed again; ``import service`` works throughout and is PyPI's file."""
    venv = tmp_path / "venv"
    # system site packages give the venv gimbal-mc's dependencies without a second download
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    _pip(python, "install", "service==0.6.0")  # with its own dependencies (python-daemon, ...)

    def service_file() -> str:
        proc = subprocess.run([str(python), "-c", "import service, pathlib; print(pathlib.Path(service.__file__).read_bytes().hex())"],
                              capture_output=True, text=True, cwd=tmp_path, timeout=60)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    before = service_file()
    _pip(python, "install", "--no-deps", "--force-reinstall", str(wheel))
    assert service_file() == before
    proc = subprocess.run([str(python), "-c", "import gimbal_mc.engine, gimbal_mc.jobs.run, gimbal_mc.service.cli; "
                           "print(gimbal_mc.engine.__file__)"], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert str(venv) in proc.stdout  # the venv's copy, not the checkout's
    _pip(python, "uninstall", "-y", "gimbal-mc")
    assert service_file() == before


def test_a_users_engine_module_does_not_shadow_the_package(tmp_path):
    """A user's own engine.py (or jobs/, service/) in the working directory is not ours."""
    (tmp_path / "engine.py").write_text("raise ImportError('the user engine.py was imported')\n")
    (tmp_path / "jobs").mkdir()
    (tmp_path / "jobs" / "__init__.py").write_text("raise ImportError('the user jobs/ was imported')\n")
    proc = subprocess.run([sys.executable, "-c", "import gimbal_mc.jobs.run, gimbal_mc.service.cli"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
