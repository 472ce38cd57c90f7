"""docker/Dockerfile and docker/compose.yaml, checked without a Docker engine: the compose
file parses; every command it runs is one the image's own CLIs accept (``gimbal-mc``'s
click parser, the ``dask`` subcommands' click parsers); the services point at each
other (scheduler address, data volume); every ``GIMBAL_MC_*`` variable it sets is a
setting the service reads and is valid; the Dockerfile builds from a slim base,
installs what those commands need, warms the Numba cache and runs as a non-root user;
and the four commands, run as processes on loopback, serve a campaign computed on the
two Dask workers.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from gimbal_mc.service.cli import parse_command
from gimbal_mc.service.settings import ENV_PREFIX, Settings

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker" / "compose.yaml"
DOCKERFILE = ROOT / "docker" / "Dockerfile"
#: compose's ${VAR}, ${VAR:-default}, ${VAR:?error} interpolation
INTERPOLATION = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>[^}]*))?\}")


@pytest.fixture(scope="module")
def compose() -> dict:
    doc = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict)
    return doc


def _command(service: dict) -> list[str]:
    cmd = service["command"]
    return shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]


def _environment(service: dict) -> dict[str, str]:
    env = service.get("environment", {})
    if isinstance(env, list):  # the ["NAME=value"] form
        env = dict(item.partition("=")[::2] for item in env)
    return {str(k): "" if v is None else str(v) for k, v in env.items()}


def _interpolate(value: str, variables: dict[str, str]) -> str:
    """Compose's interpolation of ``value`` with ``variables`` (the shell's environment)."""
    def one(m: re.Match) -> str:
        name, op, arg = m["name"], m["op"] or "", m["arg"] or ""
        present = name in variables and (variables[name] != "" or not op.startswith(":"))
        if op.endswith("?") and not present:
            raise KeyError(f"{name}: {arg}")
        if op.endswith("-") and not present:
            return arg
        return variables.get(name, "")
    return INTERPOLATION.sub(one, value)


def _by_command(compose: dict, *prefix: str) -> dict[str, dict]:
    return {name: s for name, s in compose["services"].items() if _command(s)[:len(prefix)] == list(prefix)}


def _dask_command(argv: list[str]):
    """The click context of ``dask <sub> ...``, found the way the ``dask`` CLI finds its
    subcommands (the ``dask_cli`` entry points); parsing fails on an unknown option."""
    assert argv[0] == "dask", argv
    subcommands = {ep.name: ep for ep in metadata.entry_points(group="dask_cli")}
    assert argv[1] in subcommands, f"dask has no subcommand {argv[1]!r} (has {sorted(subcommands)})"
    command = subcommands[argv[1]].load()
    return command.make_context(f"dask {argv[1]}", list(argv[2:]))


# --------------------------------------------------------------------------- compose.yaml

def test_compose_runs_the_service_a_scheduler_and_two_workers(compose):
    services = compose["services"]
    serve = _by_command(compose, "gimbal-mc", "serve")
    schedulers = _by_command(compose, "dask", "scheduler")
    workers = _by_command(compose, "dask", "worker")
    assert len(serve) == 1 and len(schedulers) == 1 and len(workers) == 2
    assert set(services) == set(serve) | set(schedulers) | set(workers)
    assert "dask-scheduler" in schedulers  # the host name the other services use
    # one image for all: the Dask workers import the same engine as the service
    images = {s.get("image") for s in services.values()}
    assert len(images) == 1 and None not in images
    for s in services.values():
        assert s["build"]["dockerfile"] == "docker/Dockerfile"
        assert (COMPOSE.parent / s["build"]["context"] / s["build"]["dockerfile"]).resolve() == DOCKERFILE


def test_the_service_command_is_one_gimbal_mc_accepts(compose):
    service, = _by_command(compose, "gimbal-mc", "serve").values()
    args = parse_command(_command(service)[1:])
    assert args.command == "serve"
    assert args.host == "0.0.0.0"
    host, port = args.scheduler.removeprefix("tcp://").rsplit(":", 1)
    (sched_name, scheduler), = _by_command(compose, "dask", "scheduler").items()
    assert host == sched_name
    sched = _dask_command(_command(scheduler)).params
    assert int(port) == int(sched["port"])
    # the data directory is the named volume
    mounts = {m.split(":")[1]: m.split(":")[0] for m in service["volumes"]}
    assert args.data_dir in mounts and mounts[args.data_dir] in compose["volumes"]
    assert any(p.split(":")[-1] == str(args.port) for p in service["ports"])
    health = " ".join(service["healthcheck"]["test"])
    assert f":{args.port}/health" in health


def test_the_dask_commands_are_ones_dask_accepts(compose):
    (sched_name, scheduler), = _by_command(compose, "dask", "scheduler").items()
    port = _dask_command(_command(scheduler)).params["port"]
    names = set()
    for worker in _by_command(compose, "dask", "worker").values():
        params = _dask_command(_command(worker)).params
        assert params["scheduler"] == f"tcp://{sched_name}:{port}"
        assert sched_name in worker.get("depends_on", [])
        names.add(params["name"])
    assert len(names) == 2  # distinct worker names


def test_dask_command_check_rejects_an_unknown_option():
    import click

    with pytest.raises(click.UsageError):
        _dask_command(["dask", "worker", "tcp://x:8786", "--no-such-option"])


def test_every_gimbal_mc_variable_is_a_valid_setting(compose, monkeypatch):
    service, = _by_command(compose, "gimbal-mc", "serve").values()
    env = _environment(service)
    ours = {k: v for k, v in env.items() if k.startswith(ENV_PREFIX)}
    assert f"{ENV_PREFIX}TOKEN" in ours  # it binds 0.0.0.0: no start without a token
    fields = {ENV_PREFIX + f.upper() for f in Settings.model_fields}
    assert set(ours) <= fields, f"not settings: {sorted(set(ours) - fields)}"

    # the token comes from the shell's environment, and compose refuses to start without it
    with pytest.raises(KeyError, match="GIMBAL_MC_TOKEN"):
        _interpolate(ours[f"{ENV_PREFIX}TOKEN"], {})
    shell = {f"{ENV_PREFIX}TOKEN": "from-the-shell"}
    for key in [k for k in os.environ if k.startswith(ENV_PREFIX)]:
        monkeypatch.delenv(key)
    for key, value in ours.items():
        monkeypatch.setenv(key, _interpolate(value, shell))
    args = parse_command(_command(service)[1:])
    settings = Settings(host=args.host)
    assert settings.token == "from-the-shell"
    settings.check_exposure()  # 0.0.0.0 with a token: allowed
    assert str(settings.data_dir) == args.data_dir


# --------------------------------------------------------------------------- Dockerfile

def _instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined."""
    out, pending = [], ""
    for line in DOCKERFILE.read_text(encoding="utf-8").splitlines():
        stripped = line.strip()
        if not pending and (not stripped or stripped.startswith("#")):
            continue
        if stripped.startswith("#"):  # a comment inside a continued instruction
            continue
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        full = pending + stripped
        pending = ""
        word, _, rest = full.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def _env() -> dict[str, str]:
    env = {}
    for word, rest in _instructions():
        if word == "ENV":
            for item in shlex.split(rest):
                key, _, value = item.partition("=")
                env[key] = value
    return env


def test_dockerfile_base_is_slim_python():
    froms = [rest for word, rest in _instructions() if word == "FROM"]
    assert len(froms) == 1
    m = re.fullmatch(r"python:(3\.\d+)-slim(-\w+)?", froms[0].split()[0])
    assert m, froms[0]
    with (ROOT / "pyproject.toml").open("rb") as f:
        requires = tomllib.load(f)["project"]["requires-python"]
    assert requires == ">=3.11" and tuple(map(int, m[1].split("."))) >= (3, 11)


def test_dockerfile_runs_as_a_non_root_user_that_owns_the_cache_and_data():
    steps = _instructions()
    users = [rest for word, rest in steps if word == "USER"]
    assert users and users[-1] not in ("root", "0", "0:0")
    user = users[-1].split(":")[0]
    env = _env()
    runs = " ".join(rest for word, rest in steps if word == "RUN")
    assert re.search(rf"useradd\b.*\b{user}\b", runs)
    cache = env["NUMBA_CACHE_DIR"]
    data = env["GIMBAL_MC_DATA_DIR"]
    chowned = " ".join(re.findall(rf"chown\s+(?:-R\s+)?{user}:{user}\s+([^&]+)", runs))
    for path in (cache, data):
        path = path.replace("$NUMBA_CACHE_DIR", cache)
        assert any(path == p or path.startswith(p.rstrip("/") + "/") for p in chowned.split()), (path, chowned)
    assert "data_dir" in Settings.model_fields


def test_dockerfile_warms_the_numba_cache_as_that_user():
    from gimbal_mc import engine

    steps = _instructions()
    words = [w for w, _ in steps]
    warm = [i for i, (w, rest) in enumerate(steps) if w == "RUN" and "engine.warmup()" in rest]
    assert warm, "no RUN step calls engine.warmup()"
    last_user = max(i for i, w in enumerate(words) if w == "USER")
    install = max(i for i, (w, rest) in enumerate(steps) if w == "RUN" and "pip install" in rest)
    # after the package is installed, as the user the containers run as (so the cache
    # files are theirs), with NUMBA_CACHE_DIR set
    assert install < last_user < warm[0]
    assert "NUMBA_CACHE_DIR" in _env()
    assert callable(engine.warmup)


def test_the_warmed_kernels_are_the_installed_ones():
    """The warm-up imports ``engine`` from the working directory first (``python -c``),
    ``gimbal-mc`` and ``dask worker`` from site-packages; Numba's cache is per source
    file, so the working directory must hold no copy of the packages."""
    workdir, copies, removed = "/", {}, set()
    warm_dir = None
    for word, rest in _instructions():
        if word == "WORKDIR":
            workdir = str(Path(workdir, rest))
        elif word == "COPY":
            *sources, dest = shlex.split(rest)
            for src in sources:
                target = Path(workdir, dest)
                if dest.endswith("/") or dest == ".":  # into that directory
                    target = target / Path(src).name
                copies[src.rstrip("/")] = str(target)
        elif word == "RUN":
            removed |= {str(Path(workdir, m)) for m in re.findall(r"rm -rf\s+(\S+)", rest)}
            if "engine.warmup()" in rest:
                warm_dir = workdir
    assert warm_dir is not None
    for package in ("engine", "jobs", "service"):
        where = copies[package]
        gone = any(where == r or where.startswith(r.rstrip("/") + "/") for r in removed)
        assert gone or Path(where).parent != Path(warm_dir), f"{package} copied to {where}, the warm-up runs in {warm_dir}"


def test_dockerfile_installs_what_the_compose_commands_run():
    steps = _instructions()
    installs = [rest for w, rest in steps if w == "RUN" and "pip install" in rest]
    assert len(installs) == 1
    m = re.search(r'pip install\s+"?\.(?:\[(?P<extras>[^\]]*)\])?"?', installs[0])
    assert m, installs[0]
    with (ROOT / "pyproject.toml").open("rb") as f:
        project = tomllib.load(f)["project"]
    extras = [e.strip() for e in (m["extras"] or "").split(",") if e.strip()]
    optional = project.get("optional-dependencies", {})
    assert set(extras) <= set(optional), f"unknown extras {set(extras) - set(optional)}"
    required = [Requirement(d) for d in list(project["dependencies"]) + [d for e in extras for d in optional[e]]]
    names = {canonicalize_name(r.name) for r in required}
    names |= {canonicalize_name(x) for r in required if r.name == "dask" for x in r.extras}  # dask[distributed]
    # gimbal-mc serve (fastapi under uvicorn, pydantic-settings) and dask scheduler/worker
    for needed in ("fastapi", "uvicorn", "pydantic-settings", "distributed"):
        assert needed in names, f"the image would lack {needed}: not in pyproject's dependencies {sorted(names)}"
    # every COPY source exists, and the package, its README and the examples are copied
    copied = set()
    for w, rest in steps:
        if w == "COPY":
            *sources, _dest = shlex.split(rest)
            for src in sources:
                assert (ROOT / src).exists(), src
                copied.add(src.rstrip("/"))
    assert {"pyproject.toml", "README.md", "engine", "jobs", "service", "examples"} <= copied


def test_dockerfile_default_command_is_one_gimbal_mc_accepts():
    import json

    cmds = [rest for w, rest in _instructions() if w == "CMD"]
    argv = json.loads(cmds[-1])
    assert argv[:2] == ["gimbal-mc", "serve"]
    args = parse_command(argv[1:])
    assert args.data_dir == _env()["GIMBAL_MC_DATA_DIR"]
    exposed = [rest for w, rest in _instructions() if w == "EXPOSE"]
    assert str(args.port) in " ".join(exposed)


# --------------------------------------------------------------------------- the commands, run

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_compose_commands_run_together_on_loopback(compose, tmp_path):
    """The four compose commands, as written but on loopback (host names and ports
    swapped for free local ones, /data for a temp dir), run as processes: a campaign
    submitted to the service runs on the two Dask workers, and its runs.parquet equals
    an in-process run's, byte for byte."""
    import distributed
    import httpx

    from gimbal_mc import engine
    from gimbal_mc.jobs.run import run_campaign
    from gimbal_mc.jobs.spec import CampaignSpec

    engine.warmup()  # compile (or load) once here, so the three processes below load the cache
    sched_port, http_port = _free_port(), _free_port()
    data = tmp_path / "data"
    token = "compose-test-token"
    words = {"0.0.0.0": "127.0.0.1", "8786": str(sched_port), "8000": str(http_port), "/data": str(data)}

    def argv(service: dict) -> list[str]:
        """The service's command with loopback addresses; the console scripts run by this Python."""
        cmd = [words.get(w, w.replace("dask-scheduler:8786", f"127.0.0.1:{sched_port}")) for w in _command(service)]
        exe = {"gimbal-mc": [sys.executable, "-m", "gimbal_mc.service.cli"], "dask": [sys.executable, "-m", "dask"]}
        return exe[cmd[0]] + cmd[1:]

    base_env = {k: v for k, v in os.environ.items() if not k.startswith(ENV_PREFIX)}
    base_env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
    procs: list[subprocess.Popen] = []

    def start(service: dict, env: dict[str, str], name: str) -> None:
        log = open(tmp_path / f"{name}.log", "wb")
        procs.append(subprocess.Popen(argv(service), cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True))
        log.close()

    def logs() -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in tmp_path.glob("*.log"))

    (serve_name, serve), = _by_command(compose, "gimbal-mc", "serve").items()
    try:
        for name, s in _by_command(compose, "dask", "scheduler").items():
            start(s, base_env, name)
        for name, s in _by_command(compose, "dask", "worker").items():
            start(s, {**base_env, "NUMBA_NUM_THREADS": "1"}, name)
        with distributed.Client(f"tcp://127.0.0.1:{sched_port}", timeout=60, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=90)
        env = {**base_env, **{k: _interpolate(v, {f"{ENV_PREFIX}TOKEN": token})
                              for k, v in _environment(serve).items()}}
        env[f"{ENV_PREFIX}DATA_DIR"] = str(data)
        start(serve, env, serve_name)
        url = f"http://127.0.0.1:{http_port}"
        headers = {"Authorization": f"Bearer {token}"}
        deadline = time.monotonic() + 90
        while True:
            assert all(p.poll() is None for p in procs), logs()
            try:
                if httpx.get(url + "/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, logs()
            time.sleep(0.1)

        spec = {"name": "compose", "seed": 5, "n_samples": 12, "t_end_s": 10.0, "gains": [0.0, 50.0],
                "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25}}}
        r = httpx.post(url + "/processes/dispersion-campaign/execution", json=spec, headers=headers)
        assert r.status_code == 201, r.text
        job_id = r.json()["jobID"]
        deadline = time.monotonic() + 120
        while (job := httpx.get(f"{url}/jobs/{job_id}", headers=headers).json())["status"] in ("accepted", "running"):
            assert time.monotonic() < deadline, logs()
            time.sleep(0.1)
        assert job["status"] == "successful", (job, logs())
        served = httpx.get(f"{url}/jobs/{job_id}/results/runs.parquet", headers=headers).content
        run_campaign(CampaignSpec.from_mapping(spec), tmp_path / "local")
        assert served == (tmp_path / "local" / "runs.parquet").read_bytes()
    finally:
        for p in reversed(procs):  # the service first, the scheduler last
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
