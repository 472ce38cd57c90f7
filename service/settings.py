"""Service settings: limits, security and worker timing, from ``GIMBAL_MC_*`` environment
variables (pydantic-settings) or the ``gimbal-mc serve`` flags, which win.

``GIMBAL_MC_TOKEN`` is shared with the command-line client, which sends it as the
bearer token; ``GIMBAL_MC_SERVER`` (the client's server URL) is not a server setting
and is ignored here.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from gimbal_mc.jobs.spec import MAX_GAINS, MAX_LEVELS, MAX_REQUIREMENTS

ENV_PREFIX = "GIMBAL_MC_"


class InsecureBind(ValueError):
    """The server would listen beyond this machine without a bearer token."""


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1). Any other name
    may resolve to a routable address, so it counts as exposed."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Every limit of the job service. Times are in seconds unless the name says days."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore")

    data_dir: Path = Field(Path("gimbal-mc-data"), description="queue.sqlite3 and jobs/<id>/ live here")
    host: str = Field("127.0.0.1", description="bind address; anything but loopback needs a token")
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    token: str | None = Field(None, description="bearer token every route but /health requires, when set")
    scheduler: str | None = Field(None, description="Dask scheduler address (tcp://HOST:8786); None: in-process")
    max_running_jobs: Annotated[int, Field(ge=1, le=64)] = 1
    max_samples_per_job: Annotated[int, Field(ge=1)] = 1_000_000
    max_queued_jobs: Annotated[int, Field(ge=1)] = 1000
    max_body_bytes: Annotated[int, Field(ge=1024)] = 1_048_576
    result_retention_days: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 30.0
    heartbeat_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 2.0
    stale_after_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 30.0
    chunk_samples: Annotated[int, Field(ge=1)] | None = Field(
        None, description="samples per chunk (progress, cancel and crash-loss granularity); None: about 1/20 "
                          "of the job, 10..2000")
    purge_interval_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 3600.0
    queue_retry_after_s: Annotated[int, Field(ge=1)] = 30
    worker_process: bool = Field(True, description="run the worker in a child process (no GIL shared with the "
                                                   "API); False: a thread of the server process")
    # ---- bounded work per request (each a 422 naming the field and the limit); the spec
    # itself caps these at jobs.spec's MAX_* whatever the server allows
    max_gains: Annotated[int, Field(ge=1, le=MAX_GAINS)] = 16
    max_requirements: Annotated[int, Field(ge=0, le=MAX_REQUIREMENTS)] = 50
    max_levels: Annotated[int, Field(ge=1, le=MAX_LEVELS)] = 100
    max_steps_per_sample: Annotated[int, Field(ge=1)] = 200_000
    max_work_steps: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 2e10
    max_json_depth: Annotated[int, Field(ge=4, le=200)] = 32
    max_int_digits: Annotated[int, Field(ge=19, le=4000)] = 20
    allowed_origins: list[str] = Field(default_factory=list, description=(
        "without a token, the browser origins (scheme://host:port) allowed to POST or DELETE besides the "
        "server's own loopback origin"))

    @field_validator("token")
    @classmethod
    def _real_token(cls, v: str | None) -> str | None:
        # a blank token would pass a truthiness check yet protect nothing
        if v is not None and not v.strip():
            raise ValueError("token: must not be empty or whitespace only (unset it to run without a token)")
        return None if v is None else v.strip()

    def check_exposure(self) -> None:
        """Raise :class:`InsecureBind` when ``host`` is not loopback and no token is set."""
        if not is_loopback(self.host) and not self.token:
            raise InsecureBind(
                f"host: refusing to listen on {self.host!r} without a bearer token; set {ENV_PREFIX}TOKEN "
                f"(allowed without a token: 127.0.0.1, ::1, localhost)")
