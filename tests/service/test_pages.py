"""The web pages in a real headless browser (Debian's chromium driven by Playwright)
against a real uvicorn server: submit an example spec through the form, watch it in
the jobs list until it is successful, open its page (summary table, report, downloads),
and see a bad spec's field named next to the form.

Every wait is on a condition in the page (Playwright's auto-waiting ``expect``), never
a fixed sleep.
"""

from __future__ import annotations

import io
import json
import re
import secrets
from pathlib import Path

import httpx
import pyarrow.parquet as pq
import pytest
from playwright.sync_api import Page, expect

pytestmark = [pytest.mark.browser, pytest.mark.slow]

#: a small campaign finishes (including its report) in a few seconds; the first job of a
#: fresh server may also load the Numba kernels from the cache
JOB_TIMEOUT_MS = 120_000
EXAMPLE = "dispersion-25pct"
N_SAMPLES = 40
T_END_S = 30.0


def _small_example(page: Page, name: str) -> dict:
    """Pick EXAMPLE from the dropdown and shrink it in the textarea; returns the spec."""
    page.select_option("#example", value=f"{EXAMPLE}.toml")
    text = page.input_value("#spec")
    spec = json.loads(text)
    assert spec["name"] == EXAMPLE  # the dropdown filled the form with that example
    spec.update(name=name, n_samples=N_SAMPLES, t_end_s=T_END_S)
    page.fill("#spec", json.dumps(spec, indent=2))
    return spec


def test_submit_example_watch_it_finish_and_open_its_results(live_server, page, tmp_path):
    page.goto(live_server.url + "/ui/")
    expect(page.locator("#list-state")).to_contain_text("updated")  # the list polled the API once
    name = f"browser-{secrets.token_hex(4)}"
    spec = _small_example(page, name)
    page.click("#submit-button")
    link = page.locator("#submitted-link")
    expect(link).to_be_visible()
    job_id = link.inner_text()

    # the job appears in the list (polled, not reloaded) and goes on to successful
    row = page.locator(f'#jobs-table tr[data-job-id="{job_id}"]')
    expect(row.locator(".job-link")).to_have_text(name)
    expect(row).to_have_attribute("data-status", "successful", timeout=JOB_TIMEOUT_MS)
    expect(row.locator(".samples")).to_have_text(f"{N_SAMPLES} / {N_SAMPLES}")
    expect(row.locator("progress")).to_have_attribute("value", "100")

    api = httpx.get(f"{live_server.url}/jobs/{job_id}").json()
    assert api["status"] == "successful" and api["name"] == name

    # the job page: status, summary table, report, downloads
    row.locator(".job-link").click()
    expect(page).to_have_url(re.compile(rf"/ui/jobs/{re.escape(job_id)}$"))
    expect(page.locator("#job-status")).to_have_attribute("data-status", "successful")
    expect(page.locator("#job-name")).to_have_text(name)
    records = httpx.get(f"{live_server.url}/jobs/{job_id}/results/summary").json()["records"]
    tables = {r["kind"] for r in records}
    assert {"marginal", "paired", "compliance"} <= tables  # the example has requirements
    for table in tables:
        shown = page.locator(f'table.summary[data-table="{table}"] tbody tr')
        expect(shown).to_have_count(sum(r["kind"] == table for r in records))
    marginal = page.locator('table.summary[data-table="marginal"]')
    expect(marginal.locator("thead")).to_contain_text("metric")
    metrics = {r["metric"] for r in records if r["kind"] == "marginal"}
    for metric in metrics:
        expect(marginal.locator("tbody")).to_contain_text(metric)

    # the verdict, computed from the statistics, heads the results
    expect(page.locator("#verdict")).to_be_visible()
    expect(page.locator("#verdict-list li").first).to_contain_text("in the mean")

    # the report's plots are images in the report frame
    frame = page.frame_locator("#report-frame")
    expect(frame.locator("img").first).to_be_visible()

    for key in ("runs", "summary", "sensitivity"):
        expect(page.locator(f"#download-{key}")).to_be_visible()
    with page.expect_download() as info:
        page.click("#download-runs")
    data = Path(info.value.path()).read_bytes()
    assert data[:4] == b"PAR1" and data[-4:] == b"PAR1"  # Parquet's magic bytes, both ends
    runs = pq.read_table(io.BytesIO(data))
    assert runs.num_rows == N_SAMPLES * len(spec["gains"])  # one row per (sample, gain)


def test_examples_offered_are_the_shipped_specs():
    from gimbal_mc.jobs.spec import CampaignSpec, load_spec
    from gimbal_mc.service.routes.pages import example_specs

    offered = {e["file"]: e for e in example_specs()}
    shipped = sorted(p.name for p in (Path(__file__).resolve().parents[2] / "examples").glob("*.toml"))
    assert sorted(offered) == shipped
    for name, example in offered.items():
        # the JSON in the dropdown is the same campaign as the TOML file
        assert CampaignSpec.from_mapping(example["spec"]) == load_spec(Path(__file__).resolve().parents[2]
                                                                       / "examples" / name)


def test_invalid_spec_names_the_field_next_to_the_form(live_server, page):
    page.goto(live_server.url + "/")  # a browser's Accept header gets the page, not JSON
    expect(page).to_have_title("gimbal-mc: jobs")
    expect(page.locator("#list-state")).to_contain_text("updated")
    errors = page.locator("#form-errors")
    jobs_before = httpx.get(f"{live_server.url}/jobs").json()["numberMatched"]

    # not JSON: refused in the page, before any request
    page.fill("#spec", '{"name": "broken", ')
    page.click("#submit-button")
    expect(errors).to_be_visible()
    expect(errors.locator("code.field")).to_have_text(["spec"])
    expect(errors).to_contain_text("not valid JSON")

    # valid JSON, invalid spec: the server's 422 problem detail, field by field
    _small_example(page, "invalid")
    spec = json.loads(page.input_value("#spec"))
    spec["n_samples"] = 0
    spec["dispersions"]["K_V"]["pct"] = -5
    page.fill("#spec", json.dumps(spec))
    page.click("#submit-button")
    fields = errors.locator("code.field")
    expect(fields).to_have_count(2)
    assert set(fields.all_inner_texts()) == {"n_samples", "dispersions.K_V.uniform.pct"}
    expect(errors).to_contain_text("greater than")  # pydantic's message states the allowed range
    expect(page.locator("#submitted-link")).to_have_count(0)
    assert httpx.get(f"{live_server.url}/jobs").json()["numberMatched"] == jobs_before  # nothing was queued

    # fixing the spec clears the errors and submits it
    spec["n_samples"], spec["dispersions"]["K_V"]["pct"] = N_SAMPLES, 25
    page.fill("#spec", json.dumps(spec))
    page.click("#submit-button")
    expect(page.locator("#submitted-link")).to_be_visible()
    expect(errors).to_be_hidden()


def test_cancel_from_the_list(live_server, page):
    page.goto(live_server.url + "/ui/")
    spec = _small_example(page, f"to-cancel-{secrets.token_hex(4)}")
    spec["n_samples"] = 50_000  # minutes of work: still queued or running when cancelled
    page.fill("#spec", json.dumps(spec))
    page.click("#submit-button")
    job_id = page.locator("#submitted-link").inner_text()
    row = page.locator(f'#jobs-table tr[data-job-id="{job_id}"]')
    # live progress: the list shows the first chunks done while the job runs
    expect(row).to_have_attribute("data-status", "running", timeout=JOB_TIMEOUT_MS)
    expect(row.locator(".samples")).not_to_have_text(re.compile(r"^0 /"), timeout=JOB_TIMEOUT_MS)
    done = int(row.locator(".samples").inner_text().split("/")[0])
    assert 0 < done < spec["n_samples"]
    expect(row.locator("progress")).not_to_have_attribute("value", "0")
    row.locator("button.cancel").click()
    expect(row).to_have_attribute("data-status", "dismissed")
    expect(row.locator("button.cancel")).to_have_count(0)  # nothing left to cancel
    assert httpx.get(f"{live_server.url}/jobs/{job_id}").json()["status"] == "dismissed"

    # its page offers the chunks it had finished
    row.locator(".job-link").click()
    expect(page.locator("#job-status")).to_have_attribute("data-status", "dismissed")
    parts = page.locator("#parts-list a.part")
    expect(parts.first).to_be_visible()
    with page.expect_download() as info:
        parts.first.click()
    chunk = pq.read_table(info.value.path())
    assert chunk.num_rows > 0 and chunk.num_rows % len(spec["gains"]) == 0


def test_with_a_bearer_token(server_factory, page):
    """The pages load without the token; the API calls, the report and the downloads
    need it, and the page sends the one typed into its token field."""
    token = secrets.token_urlsafe(16)
    server = server_factory(token=token, heartbeat_s=0.5, stale_after_s=5)
    page.goto(server.url + "/")  # a browser's landing page needs no token either
    expect(page).to_have_title("gimbal-mc: jobs")
    assert httpx.get(server.url + "/").status_code == 401  # the JSON landing does
    expect(page.locator("#list-state")).to_contain_text("Unauthorized")
    expect(page.locator("#list-state")).to_contain_text("bearer token")

    page.fill("#token", "wrong")
    page.click("#token-save")
    expect(page.locator("#list-state")).to_contain_text("wrong bearer token")
    page.fill("#token", token)
    page.click("#token-save")
    expect(page.locator("#list-state")).to_contain_text("updated")
    expect(page.locator("#token-state")).to_have_text("token set for this tab")
    assert page.evaluate("sessionStorage.getItem('gimbal-mc.token')") == token

    _small_example(page, "with-token")
    page.click("#submit-button")
    job_id = page.locator("#submitted-link").inner_text()
    page.locator("#submitted-link").click()
    expect(page.locator("#job-status")).to_have_attribute("data-status", "successful", timeout=JOB_TIMEOUT_MS)
    expect(page.locator('table.summary[data-table="marginal"] tbody tr').first).to_be_visible()
    expect(page.frame_locator("#report-frame").locator("img").first).to_be_visible()
    with page.context.expect_page() as opened:
        page.click("#report-link")  # the report on its own, in a new tab
    expect(opened.value.locator("img").first).to_be_visible()
    opened.value.close()
    with page.expect_download() as info:
        page.click("#download-summary")
    data = Path(info.value.path()).read_bytes()
    assert data[:4] == b"PAR1" and data[-4:] == b"PAR1"
    with server.client() as client:
        expected = client.get(f"/jobs/{job_id}/results/summary.parquet").raise_for_status().content
    assert data == expected  # the file itself, fetched with the token
    assert httpx.get(f"{server.url}/jobs/{job_id}/results/summary.parquet").status_code == 401
