"""A real job service for the tests: ``gimbal-mc serve`` (uvicorn) in a subprocess on a
free loopback port, with its own data directory and ``GIMBAL_MC_*`` settings.

``live_server`` is one server per test module; ``server_factory`` starts servers with
chosen settings for one test (``server_factory(token="s3cret", stale_after_s=3)``).
Either object has ``.url``, ``.data_dir``, ``.proc``, ``.client()``, ``.restart()``,
``.stop()`` (SIGTERM) and ``.kill()`` (SIGKILL); its log is ``.log_path``.

``browser`` (one headless Chromium per module) and ``page`` (a fresh context per test,
failing the test on any JavaScript error) serve the browser tests.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import pytest

# the helpers live in servers.py: test files import them from there (``from servers import
# wait_for``), by a name no other folder's conftest.py shares
from servers import CHROMIUM, CHROMIUM_ARGS, LiveServer


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator:
    servers: list[LiveServer] = []

    def start(**settings: Any) -> LiveServer:
        base = tmp_path / f"server{len(servers)}"
        base.mkdir()
        server = LiveServer(base, **settings)
        servers.append(server)
        return server.start()

    yield start
    for server in servers:
        server.kill()


@pytest.fixture(scope="module")
def live_server(tmp_path_factory) -> Iterator[LiveServer]:
    server = LiveServer(tmp_path_factory.mktemp("live_server"), max_samples_per_job=50_000,
                        max_body_bytes=65_536, heartbeat_s=0.5, stale_after_s=5, chunk_samples=200).start()
    yield server
    server.kill()


# --------------------------------------------------------------------------- the browser tests

@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} not found: install Debian's chromium (apt-get install -y chromium), "
                    "as .ci/run does")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture
def page(browser, tmp_path):
    context = browser.new_context(accept_downloads=True)
    context.set_default_timeout(15_000)
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    yield pg
    context.close()
    assert not errors, f"JavaScript errors in the page: {errors}"
