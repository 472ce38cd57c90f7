"""The image of docker/Dockerfile, built and run with buildah (no Docker daemon): what
tests/docker/test_image.py and benchmarks/image_first_chunk.py share.

:func:`build` runs ``docker/buildah/build.sh`` (which keeps its base image and buildah's
storage in the cache directory outside the checkout); :class:`Container` is one working
container of the image, in which processes run with ``buildah run --isolation chroot``.
Chroot isolation shares the host's network, so a server started in a container on
127.0.0.1:PORT is reached from the host at the same address, as with ``--network host``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BUILD = ROOT / "docker" / "buildah" / "build.sh"
TAG = "localhost/gimbal-mc:test"


def cache_dir() -> Path:
    """Where build.sh keeps buildah's storage and the base (its GIMBAL_MC_IMAGE_CACHE)."""
    return Path(os.environ.get("GIMBAL_MC_IMAGE_CACHE") or ROOT.parent / ".cache" / "gimbal-mc-image")


def buildah_env() -> dict[str, str]:
    """The environment for buildah commands: build.sh's storage, not the machine's default."""
    return {**os.environ, "CONTAINERS_STORAGE_CONF": str(cache_dir() / "storage.conf")}


def unavailable() -> str | None:
    """Why the image cannot be built here, or None."""
    if os.geteuid() != 0:
        return "building the image needs root (debootstrap, buildah's chroot isolation)"
    missing = [t for t in ("buildah", "debootstrap") if shutil.which(t) is None]
    if missing:
        return f"{' and '.join(missing)} not installed (apt-get install buildah debootstrap)"
    return None


def buildah(*args: str, timeout: float = 300) -> str:
    """Run ``buildah ARGS`` on build.sh's storage; its stdout, stripped (fails loudly)."""
    p = subprocess.run(["buildah", *args], env=buildah_env(), capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"buildah {' '.join(args)} exited with {p.returncode}:\n{p.stderr}")
    return p.stdout.strip()


def image_exists(tag: str = TAG) -> bool:
    p = subprocess.run(["buildah", "inspect", "--type", "image", tag], env=buildah_env(), capture_output=True)
    return p.returncode == 0


#: what the build reads from the checkout: the Dockerfile's COPY sources and docker/
CONTEXT = ("pyproject.toml", "README.md", "engine", "jobs", "service", "examples", "docker")
#: the part of it the package's code is: what host and image must share
CODE = ("pyproject.toml", "engine", "jobs", "service")


def digest(root: Path = ROOT, tops: tuple[str, ...] = CODE) -> str:
    """sha256 over the files under ``tops`` of ``root`` (names and contents)."""
    import hashlib

    h = hashlib.sha256()
    for top in tops:
        path = root / top
        files = [path] if path.is_file() else [f for f in path.rglob("*") if f.is_file()
                                                and "__pycache__" not in f.parts]
        for f in sorted(files):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def snapshot(dest: Path) -> Path:
    """A copy of the build context in ``dest``: built from it, the image holds the code of
    one moment even while others edit the checkout."""
    for top in CONTEXT:
        src = ROOT / top
        if src.is_file():
            shutil.copy2(src, dest / top)
        else:
            shutil.copytree(src, dest / top, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return dest


def build(tag: str = TAG, *, log: Path | None = None, python: str | None = None,
          context: Path = ROOT) -> float:
    """Build the image with build.sh (base made first when not cached) from ``context`` (the
    checkout, or a :func:`snapshot` of it); the seconds it took. ``python``: the
    interpreter whose package versions the image is pinned to."""
    import sys

    # the cache stays beside the checkout whatever the context
    env = {**os.environ, "PYTHON": python or sys.executable, "GIMBAL_MC_IMAGE_CACHE": str(cache_dir())}
    t0 = time.perf_counter()
    p = subprocess.run(["bash", str(context / BUILD.relative_to(ROOT)), tag], env=env, capture_output=True,
                       text=True)
    seconds = time.perf_counter() - t0
    if log is not None:
        log.write_text(p.stderr)
    if p.returncode != 0:
        raise RuntimeError(f"{BUILD} exited with {p.returncode}:\n{p.stderr[-6000:]}")
    return seconds


def config(tag: str = TAG) -> dict:
    """The image's OCI configuration (User, Env, Cmd, WorkingDir, ...)."""
    return json.loads(buildah("inspect", "--type", "image", tag))["OCIv1"]["config"]


def image_size_bytes(tag: str = TAG) -> int:
    """The image's size: its layers, uncompressed, as stored (``buildah images`` shows the
    same figure rounded)."""
    manifest = json.loads(json.loads(buildah("inspect", "--type", "image", tag))["Manifest"])
    return sum(layer["size"] for layer in manifest["layers"])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Container:
    """A working container of ``image``; :meth:`start` runs a long-lived process in it,
    :meth:`exec` a short one. :meth:`close` (or leaving the ``with`` block) stops the
    processes and removes the container."""

    def __init__(self, image: str = TAG, *, name: str = "ctr", logs: Path | None = None):
        self.name = f"gimbal-mc-test-{name}-{uuid.uuid4().hex[:8]}"
        self.logs = logs
        self.procs: list[subprocess.Popen] = []
        buildah("from", "--quiet", "--pull-never", "--name", self.name, image)

    def __enter__(self) -> "Container":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _argv(self, argv: list[str], env: dict[str, str] | None, user: str | None) -> list[str]:
        cmd = ["buildah", "run", "--isolation", "chroot"]
        if user is not None:
            cmd += ["--user", user]  # default: the image's own USER
        for k, v in (env or {}).items():
            cmd += ["--env", f"{k}={v}"]
        return cmd + [self.name, "--", *argv]

    def exec(self, argv: list[str], *, env: dict[str, str] | None = None, user: str | None = None,
             timeout: float = 120) -> subprocess.CompletedProcess:
        return subprocess.run(self._argv(argv, env, user), env=buildah_env(), capture_output=True, text=True,
                              timeout=timeout)

    def start(self, argv: list[str], *, env: dict[str, str] | None = None, label: str = "main") -> subprocess.Popen:
        """Run ``argv`` in the container in the background, output to ``logs/NAME-label.log``.
        Its own process group: buildah does not pass a SIGTERM on to the command it runs, so
        :meth:`close` signals the whole group (buildah, its chroot runtime and the command)."""
        log_path = (self.logs or Path("/tmp")) / f"{self.name}-{label}.log"
        with open(log_path, "wb") as log:
            p = subprocess.Popen(self._argv(argv, env, None), env=buildah_env(), stdout=log,
                                 stderr=subprocess.STDOUT, start_new_session=True)
        p.log_path = log_path  # type: ignore[attr-defined]
        self.procs.append(p)
        return p

    def mount(self) -> Path:
        """The container's root filesystem, seen from the host."""
        return Path(buildah("mount", self.name))

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        self.procs.clear()
        subprocess.run(["buildah", "rm", self.name], env=buildah_env(), capture_output=True)


def logs(procs: list[subprocess.Popen], tail: int = 3000) -> str:
    """The last ``tail`` characters of each process's log, for assertion messages."""
    out = []
    for p in procs:
        path = Path(getattr(p, "log_path", ""))
        if path.is_file():
            out.append(f"--- {path.name} (exit {p.poll()})\n{path.read_text(errors='replace')[-tail:]}")
    return "\n".join(out)


# --------------------------------------------------------------------------- Parquet comparison

#: Parquet file metadata whose value depends on where the package runs, not on what it
#: computed: the source checkout's commit (jobs.store.git_commit; an installed package,
#: as in the image, has none and writes "").
ENVIRONMENT_KEYS = frozenset({b"gimbal_mc.git_commit"})


def parquet_difference(a: bytes, b: bytes) -> dict[bytes, tuple[bytes, bytes]] | None:
    """None when ``a`` and ``b`` are the same bytes. Otherwise asserts that they differ only
    in the values of :data:`ENVIRONMENT_KEYS` in the footer's key-value metadata: the bytes
    before the footer (every data page, dictionary page and page index) are identical,
    the footers' row groups, column chunks and statistics are equal, the Arrow schemas are
    equal with their field metadata, and every other key-value pair is equal. Returns the
    differing pairs {key: (a's value, b's value)}."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if a == b:
        return None

    def split(data: bytes) -> tuple[bytes, pq.FileMetaData]:
        assert data[:4] == data[-4:] == b"PAR1", "not a Parquet file"
        footer_len = int.from_bytes(data[-8:-4], "little")
        return data[:len(data) - 8 - footer_len], pq.read_metadata(pa.BufferReader(data))

    (body_a, meta_a), (body_b, meta_b) = split(a), split(b)
    assert body_a == body_b, "the data pages differ (not only the footer)"
    # serialized_size is the footer's own length, which the longer commit changes
    layout_a, layout_b = ({k: v for k, v in m.to_dict().items() if k != "serialized_size"} for m in (meta_a, meta_b))
    assert layout_a == layout_b, "the row groups or column chunks differ"
    schema_a, schema_b = (pq.read_schema(pa.BufferReader(x)) for x in (a, b))
    assert schema_a.remove_metadata().equals(schema_b.remove_metadata(), check_metadata=True), \
        "the Arrow schemas (types or field metadata) differ"
    kv_a, kv_b = dict(meta_a.metadata or {}), dict(meta_b.metadata or {})
    # ARROW:schema is the serialized Arrow schema, which embeds the key-value pairs again
    kv_a.pop(b"ARROW:schema", None)
    kv_b.pop(b"ARROW:schema", None)
    assert set(kv_a) == set(kv_b), f"the metadata keys differ: {set(kv_a) ^ set(kv_b)}"
    differ = {k: (kv_a[k], kv_b[k]) for k in kv_a if kv_a[k] != kv_b[k]}
    assert set(differ) <= ENVIRONMENT_KEYS, \
        f"metadata differs beyond {sorted(ENVIRONMENT_KEYS)}: {sorted(set(differ) - ENVIRONMENT_KEYS)}"
    return differ
