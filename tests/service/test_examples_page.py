"""The example specs ship in the package: the web form's dropdown offers them when the
server runs from an empty directory (no examples/ beside it), and `gimbal-mc examples`
writes the same files."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from playwright.sync_api import sync_playwright

from gimbal_mc.service.cli import main

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = os.environ.get("CHROMIUM_PATH", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SHIPPED = sorted(p.name for p in (ROOT / "examples").glob("*.toml"))


def test_examples_copy_writes_the_repository_files(tmp_path, capsys):
    assert SHIPPED
    assert main(["examples", "--copy", str(tmp_path / "ex")]) == 0
    for name in SHIPPED:
        assert (tmp_path / "ex" / name).read_bytes() == (ROOT / "examples" / name).read_bytes()
    # a second copy would overwrite the user's edits: refused, naming the option, exit 2
    (tmp_path / "ex" / SHIPPED[0]).write_text("# edited\n")
    assert main(["examples", "--copy", str(tmp_path / "ex")]) == 2
    assert "--copy:" in capsys.readouterr().err
    assert (tmp_path / "ex" / SHIPPED[0]).read_text() == "# edited\n"


@pytest.mark.browser
@pytest.mark.slow
def test_dropdown_is_filled_when_the_server_runs_from_an_empty_directory(server_factory, tmp_path):
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} not found: install Debian's chromium (apt-get install -y chromium), as .ci/run does")
    empty = tmp_path / "empty"
    empty.mkdir()
    server = server_factory(cwd=empty)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
            try:
                page = browser.new_page()
                page.goto(f"{server.url}/ui")
                values = page.eval_on_selector_all("#example option", "els => els.map(e => e.value)")
            finally:
                browser.close()
    finally:
        server.kill()
    assert sorted(v for v in values if v) == SHIPPED
    assert list(empty.iterdir()) == []
