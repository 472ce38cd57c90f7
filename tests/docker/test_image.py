"""The image itself: docker/Dockerfile built with buildah (docker/buildah/build.sh, on a
Debian-made stand-in for python:3.11-slim, no Docker daemon), then run.

- the image runs as a non-root user that cannot change the installed package;
- the job service from the image (its own default command, on loopback, with a bearer
  token) runs a campaign whose runs.parquet and summary.parquet are those of an
  in-process run of the same spec on the host, bit for bit;
- docker/compose.yaml's topology from the same image (a scheduler, two single-threaded
  workers and the service with --scheduler, each in its own container) gives the same
  bits, with both workers computing chunks.

The image's packages are pinned to this Python's versions (build.sh), which is what makes
bitwise equality with the host a fair demand. The only bytes that may differ are the
footer's ``gimbal_mc.git_commit``: the host runs from a checkout, the image from an
installed package that has no commit (buildah_image.parquet_difference checks that
nothing else differs, the data pages included).

Where buildah or root is missing, the tests are skipped, except under CI=true, where
.ci/run installs buildah and they must run.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import httpx
import pytest

import buildah_image as bi
from test_compose import COMPOSE, _by_command, _command, _environment, _interpolate

pytestmark = [
    pytest.mark.docker, pytest.mark.slow,
    # this Python (the client) against the image's Debian 3.11.2: a micro version apart,
    # which dask reports; the bitwise comparison is what says whether anything differs
    pytest.mark.filterwarnings("ignore::distributed.versions.VersionMismatchWarning"),
]

#: the campaign every test submits: all five friction parameters dispersed, the default
#: gains (0 and the preset's K_s), the full 150 s; 60 samples are 6 chunks of 10
SPEC = {"name": "image", "seed": 16, "n_samples": 60, "t_end_s": 150.0,
        "requirements": ["settling_time_2pct_s <= 70"],
        "dispersions": {p: {"kind": "uniform", "pct": 25} for p in ("K_V", "T_C", "T_DL", "T_S", "sigma")}}
RESULTS = ("runs.parquet", "summary.parquet")
TOKEN = "image-test-token"
START_TIMEOUT_S = 180.0
JOB_TIMEOUT_S = 300.0


#: the package's code as this process imported it (test_compose, imported above, imports
#: gimbal_mc): the host side of every comparison runs this code
IMPORTED = bi.digest()


@pytest.fixture(scope="module")
def context(tmp_path_factory) -> Path:
    """The build context, copied now: on a checkout others are editing, the image is then
    built from the code this process runs, not from whatever the checkout holds minutes
    later when the build copies it."""
    path = bi.snapshot(tmp_path_factory.mktemp("context"))
    if bi.digest(path) != IMPORTED:
        pytest.fail("the checkout's code changed after this process imported it: rerun the tests",
                    pytrace=False)
    return path


@pytest.fixture(scope="module")
def image(tmp_path_factory, context, host_results) -> str:
    reason = bi.unavailable()
    if reason is not None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but the image cannot be built: {reason}")
        pytest.skip(f"{reason}; these tests run in CI (.ci/run installs buildah)")
    if os.environ.get("GIMBAL_MC_IMAGE_REUSE") == "1" and os.environ.get("CI") != "true" and bi.image_exists():
        return bi.TAG  # iterating on the tests by hand: the image build.sh made last
    log = tmp_path_factory.mktemp("build") / "build.log"
    seconds = bi.build(log=log, context=context)
    print(f"\nimage {bi.TAG} built in {seconds:.0f} s ({bi.image_size_bytes() / 1e6:.0f} MB); "
          + " ".join(line for line in log.read_text().splitlines() if line.startswith("build.sh:")))
    return bi.TAG


@pytest.fixture(scope="module")
def host_results(tmp_path_factory, context) -> dict[str, bytes]:
    """The same campaign run in this process (gimbal-mc run's code path, no server), right
    after the context is copied, so that the modules it imports lazily are those too."""
    from gimbal_mc.jobs.run import run_campaign
    from gimbal_mc.jobs.spec import CampaignSpec

    out = tmp_path_factory.mktemp("host") / "out"
    run_campaign(CampaignSpec.from_mapping(SPEC), out)
    return {name: (out / name).read_bytes() for name in RESULTS}


def _wait_healthy(url: str, procs, timeout: float = START_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    while True:
        assert all(p.poll() is None for p in procs), bi.logs(procs)
        try:
            if httpx.get(url + "/health", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, f"no /health within {timeout:.0f} s\n{bi.logs(procs)}"
        time.sleep(0.2)


def _run_job(url: str, procs) -> dict[str, bytes]:
    """Submit SPEC with the token, wait for it, download the result files."""
    headers = {"Authorization": f"Bearer {TOKEN}"}
    assert httpx.get(url + "/jobs", timeout=10).status_code == 401  # the token is required
    r = httpx.post(url + "/processes/dispersion-campaign/execution", json=SPEC, headers=headers, timeout=30)
    assert r.status_code == 201, r.text
    job_id = r.json()["jobID"]
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while (job := httpx.get(f"{url}/jobs/{job_id}", headers=headers, timeout=10).json())["status"] in \
            ("accepted", "running"):
        assert time.monotonic() < deadline, (job, bi.logs(procs))
        time.sleep(0.2)
    assert job["status"] == "successful", (job, bi.logs(procs))
    out = {}
    for name in RESULTS:
        r = httpx.get(f"{url}/jobs/{job_id}/results/{name}", headers=headers, timeout=30)
        assert r.status_code == 200, r.text
        out[name] = r.content
    return out


def _assert_same_as_host(served: dict[str, bytes], host: dict[str, bytes]) -> None:
    for name in RESULTS:
        differ = bi.parquet_difference(served[name], host[name])
        if differ is None:
            print(f"{name}: byte-identical to the host's ({len(host[name])} bytes)")
        else:
            # the image's package is installed, not a checkout: no commit to record
            assert differ[b"gimbal_mc.git_commit"][0] == b"", differ
            print(f"{name}: identical to the host's but for {sorted(k.decode() for k in differ)} "
                  f"(image {differ[b'gimbal_mc.git_commit'][0]!r}, host {differ[b'gimbal_mc.git_commit'][1]!r})")


def test_the_image_runs_as_a_user_who_cannot_change_the_package(image, tmp_path):
    cfg = bi.config(image)
    assert cfg.get("User") == "gimbal", cfg.get("User")
    with bi.Container(image, name="user", logs=tmp_path) as ctr:
        # no --user: the image's own USER, as docker run uses it
        p = ctr.exec(["sh", "-c", 'id -u; stat -c %u /data "$NUMBA_CACHE_DIR"; ls "$NUMBA_CACHE_DIR"/*/ | wc -l; '
                      'python -c "import gimbal_mc.engine as e, os; print(os.path.dirname(e.__file__))"'])
        assert p.returncode == 0, p.stderr
        uid, data_owner, cache_owner, cache_files, package_dir = p.stdout.split()
        assert uid != "0" and data_owner == cache_owner == uid  # writes its data and cache, as itself
        assert int(cache_files) > 0  # the kernels compiled at build time are there
        assert package_dir.startswith("/usr/local/lib/python3.11/site-packages/")
        p = ctr.exec(["touch", f"{package_dir}/__init__.py"])
        assert p.returncode != 0 and "Permission denied" in p.stderr, (p.returncode, p.stderr)


def test_the_service_from_the_image_serves_the_hosts_bits(image, host_results, tmp_path):
    """The image's default command, with the host and port swapped for loopback ones."""
    port = bi.free_port()
    cmd = bi.config(image)["Cmd"]
    assert cmd[:2] == ["gimbal-mc", "serve"]
    argv = [{"0.0.0.0": "127.0.0.1", "8000": str(port)}.get(w, w) for w in cmd]
    with bi.Container(image, name="serve", logs=tmp_path) as ctr:
        proc = ctr.start(argv, env={"GIMBAL_MC_TOKEN": TOKEN})
        url = f"http://127.0.0.1:{port}"
        _wait_healthy(url, [proc])
        served = _run_job(url, [proc])
    _assert_same_as_host(served, host_results)


def test_the_compose_topology_from_the_image_serves_the_hosts_bits(image, host_results, tmp_path):
    """compose.yaml's four services, each in its own container of the image, their
    commands as written but on loopback (chroot isolation shares the host's network, so
    the host names become 127.0.0.1 and the ports free ones)."""
    import distributed
    import yaml

    compose = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    sched_port, http_port = bi.free_port(), bi.free_port()
    words = {"0.0.0.0": "127.0.0.1", "8786": str(sched_port), "8000": str(http_port),
             "tcp://dask-scheduler:8786": f"tcp://127.0.0.1:{sched_port}"}

    def argv(service: dict) -> list[str]:
        return [words.get(w, w) for w in _command(service)]

    def env(service: dict) -> dict[str, str]:
        return {k: _interpolate(v, {"GIMBAL_MC_TOKEN": TOKEN}) for k, v in _environment(service).items()}

    containers: list[bi.Container] = []
    procs = []

    def start(name: str, service: dict):
        ctr = bi.Container(image, name=name, logs=tmp_path)
        containers.append(ctr)
        procs.append(ctr.start(argv(service), env=env(service), label=name))

    (serve_name, serve), = _by_command(compose, "gimbal-mc", "serve").items()
    workers = _by_command(compose, "dask", "worker")
    try:
        for name, s in _by_command(compose, "dask", "scheduler").items():
            start(name, s)
        for name, s in workers.items():
            start(name, s)
        address = f"tcp://127.0.0.1:{sched_port}"
        with distributed.Client(address, timeout=START_TIMEOUT_S, set_as_default=False) as client:
            client.wait_for_workers(len(workers), timeout=START_TIMEOUT_S)
            start(serve_name, serve)
            url = f"http://127.0.0.1:{http_port}"
            _wait_healthy(url, procs)
            served = _run_job(url, procs)
            threads = client.nthreads()
            executed = client.run(lambda dask_worker: (dask_worker.name, dask_worker.state.executed_count))
        # the two single-threaded workers of compose.yaml, each of which computed chunks
        assert sorted(threads.values()) == [1] * len(workers), threads
        assert sorted(name for name, _ in executed.values()) == sorted(workers), executed
        assert all(n > 0 for _, n in executed.values()), executed
    finally:
        for ctr in reversed(containers):  # the service first, the scheduler last
            ctr.close()
    _assert_same_as_host(served, host_results)
