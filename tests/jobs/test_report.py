"""The campaign report: self-contained, well-formed, NaN-safe, reproducible; the CLI rebuilds it."""

import base64
import json
import math
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gimbal_mc.jobs import store
from gimbal_mc.jobs.report import HEADLINE, build_report
from gimbal_mc.jobs.run import run_campaign
from gimbal_mc.jobs.spec import CampaignSpec, load_spec
from gimbal_mc.jobs.trajectories import trajectory_subset
from gimbal_mc.service.cli import main

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
SPEC = {
    "name": "report-small", "seed": 11, "n_samples": 30, "t_end_s": 40.0, "gains": [0.0, 50.0],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25},
                    "T_S": {"kind": "uniform", "pct": 25}},
    "requirements": ["settling_time_5pct_s <= 40", "overshoot_pct <= 12"],
}
SECTIONS = ("Runs and unsettled responses", "Headline statistics", "Distributions: settling time and overshoot",
            "Paired differences of the settling time", "Drivers: Spearman rank correlation",
            "Step-response envelope", "Campaign spec")
PNG = b"\x89PNG\r\n\x1a\n"
IMAGE_RE = re.compile(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"')


class Balance(HTMLParser):
    """Checks that block tags open and close in order."""

    TRACKED = {"html", "head", "body", "section", "div", "table", "thead", "tbody", "tr", "figure", "pre", "dl"}

    def __init__(self):
        super().__init__()
        self.stack, self.errors = [], []

    def handle_starttag(self, tag, attrs):
        if tag in self.TRACKED:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag in self.TRACKED:
            if not self.stack or self.stack[-1] != tag:
                self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
            else:
                self.stack.pop()


def check_html(text):
    parser = Balance()
    parser.feed(text)
    parser.close()
    assert parser.errors == [] and parser.stack == []
    assert "http://" not in text and "https://" not in text
    images = IMAGE_RE.findall(text)
    for data in images:
        assert base64.b64decode(data, validate=True).startswith(PNG)
    return images


class Content(HTMLParser):
    """The visible content of a report, per section id: its h2, the cell texts of its tables
    (row by row, header first), its list items, <pre> texts and figure captions."""

    def __init__(self):
        super().__init__()
        self.sections, self.title, self.section, self.open = {}, "", None, []

    def handle_starttag(self, tag, attrs):
        if tag == "section":
            self.section = dict(attrs)["id"]
            self.sections[self.section] = {"h2": "", "tables": [], "li": [], "pre": [], "captions": []}
        elif tag == "table":
            self.here("tables").append([])
        elif tag == "tr":
            self.here("tables")[-1].append([])
        elif tag in ("th", "td"):
            self.here("tables")[-1][-1].append("")
        elif tag in ("li", "pre", "figcaption"):
            self.here({"li": "li", "pre": "pre", "figcaption": "captions"}[tag]).append("")
        self.open.append(tag)

    def handle_endtag(self, tag):
        self.open.pop()
        if tag == "section":
            self.section = None

    def here(self, key):
        return self.sections[self.section][key]

    def handle_data(self, data):
        inside = set(self.open)
        if "title" in inside:
            self.title += data
        if self.section is None:
            return
        if self.open and self.open[-1] == "h2":
            self.sections[self.section]["h2"] += data
        if inside & {"th", "td"}:
            self.here("tables")[-1][-1][-1] += data
        for tag, key in (("li", "li"), ("pre", "pre"), ("figcaption", "captions")):
            if tag in inside:
                self.here(key)[-1] += data


def content(path):
    parser = Content()
    parser.feed(path.read_text(encoding="utf-8"))
    parser.close()
    return parser


def cell(text):
    """A table cell as the number it shows (NaN for n/a), or its text."""
    if text == "n/a":
        return math.nan
    try:
        return float(text)
    except ValueError:
        return text


def assert_table_shows(rows, frame):
    """The rendered table (header + rows of cell texts) shows ``frame``: the same columns, and
    every value to the 5 significant digits the report prints (counts exactly)."""
    header, *body = rows
    assert header == list(frame.columns)
    assert len(body) == len(frame)
    for shown, (_, want) in zip(body, frame.iterrows()):
        for col, text in zip(header, shown):
            got, value = cell(text), want[col]
            if isinstance(value, str):
                assert got == value, col
            elif value is None or (isinstance(value, float) and math.isnan(value)):
                assert isinstance(got, float) and math.isnan(got), col
            elif isinstance(value, (bool, np.bool_)):
                assert text == str(value), col
            else:
                assert got == pytest.approx(float(value), rel=5e-5, abs=1e-300), (col, text, value)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    run_campaign(CampaignSpec.from_mapping(SPEC), out, chunk=30)
    return out


def test_run_writes_a_self_contained_report(campaign):
    text = (campaign / "report.html").read_text(encoding="utf-8")
    assert "<title>report-small</title>" in text
    for title in SECTIONS:
        assert f"<h2>{title}" in text, title
    images = check_html(text)
    assert len(images) >= 5
    # at t_end 40 s no run settles in the 2 % band: counted, said, and the plots still render
    assert "without a value" in text
    traj = pq.read_table(campaign / "trajectories.parquet")
    assert traj.schema.metadata[b"gimbal_mc.spec"] == (campaign / "spec.json").read_bytes()


def test_report_is_reproducible_and_the_cli_rebuilds_it(campaign, capsys):
    first = (campaign / "report.html").read_bytes()
    (campaign / "report.html").unlink()
    assert main(["report", str(campaign)]) == 0
    assert capsys.readouterr().out.strip() == str(campaign / "report.html")
    assert (campaign / "report.html").read_bytes() == first
    cached = (campaign / "trajectories.parquet").read_bytes()
    (campaign / "trajectories.parquet").unlink()  # recomputed: same trajectories, same report
    build_report(campaign)
    assert (campaign / "trajectories.parquet").read_bytes() == cached
    assert (campaign / "report.html").read_bytes() == first


def test_cli_refuses_an_incomplete_directory(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "dir:" in capsys.readouterr().err


def test_trajectory_subset_is_the_campaign_samples(campaign):
    spec = CampaignSpec.from_mapping(SPEC)
    traj = trajectory_subset(spec, campaign, n=5, dt_out_s=0.5)
    assert list(traj.columns) == ["gain", "sample", "t_s", "beta_rad"]
    assert sorted(traj["gain"].unique()) == [0.0, 50.0]
    assert sorted(traj["sample"].unique()) == [0, 1, 2, 3, 4]
    t = np.sort(traj["t_s"].unique())
    assert t[0] == 0.0 and np.allclose(np.diff(t), 0.5) and t[-1] == pytest.approx(40.0)
    assert traj["beta_rad"].dtype == np.float32
    assert traj.equals(trajectory_subset(spec, campaign, n=5, dt_out_s=0.5))
    assert trajectory_subset(spec, campaign, n=1000)["sample"].nunique() == 30


def test_one_at_a_time_design_gets_a_case_table(tmp_path):
    base = load_spec(EXAMPLES / "paper-oat.toml")
    spec = CampaignSpec.from_mapping({**base.model_dump(mode="json"), "t_end_s": 40.0})
    run_campaign(spec, tmp_path, chunk=100)
    text = (tmp_path / "report.html").read_text(encoding="utf-8")
    assert "<h2>Cases" in text and "<h2>Distributions" not in text
    for case in ("nominal", "K_V+20%", "T_S-20%"):
        assert f"<td>{case}</td>" in text
    images = check_html(text)
    assert len(images) >= 2  # tornado and envelope


def test_report_shows_what_the_campaign_files_say(campaign):
    page = content(campaign / "report.html")
    spec_text = (campaign / "spec.json").read_text()
    assert page.title == json.loads(spec_text)["name"]
    headings = [s["h2"] for s in page.sections.values()]
    assert len(headings) == len(SECTIONS) + 2 and all(h.startswith(t) for h, t in zip(headings, [
        "Verdict", *SECTIONS[:-1], "Provenance (as recorded in every Parquet file)", SECTIONS[-1]]))
    # the verdict: every sentence of verdict.json, in order, one item per (level, gain) and one per remark
    verdict = store.read_verdict(campaign)
    items = [" ".join(e["sentences"]) for e in verdict["gains"]]
    items += verdict["sentences"][sum(len(e["sentences"]) for e in verdict["gains"]):]
    assert page.sections["verdict"]["li"] == items
    # the headline tables: the summary files' numbers, as printed
    summary = store.read_summaries(campaign)
    tables = page.sections["headline"]["tables"]
    marginal = summary["marginal"][summary["marginal"]["metric"].isin(HEADLINE)]
    assert_table_shows(tables[0], marginal[["feedback", "metric", "n", "n_nan", "mean", "p50", "p95", "max",
                                            "tolerance_upper", "p_comply"]])
    paired = summary["paired"][summary["paired"]["metric"].isin(HEADLINE)]
    assert_table_shows(tables[1], paired[["feedback", "metric", "n_pairs", "mean_diff", "mean_diff_t_ci_low",
                                          "mean_diff_t_ci_high", "win_rate", "win_wilson_ci_low",
                                          "win_wilson_ci_high", "n_only_gain_settled", "n_only_baseline_settled"]])
    assert tables[2][0][:3] == ["feedback", "metric", "quantile"]
    assert len(tables[2]) == len(summary["quantile_diff"]) + 1
    assert_table_shows(tables[-1], summary["compliance"][["feedback", "requirement", "n", "successes", "probability",
                                                          "cp_ci_low", "cp_ci_high"]])
    runs = pq.read_table(campaign / "runs.parquet").to_pandas()
    counts = page.sections["runs"]["tables"][0]
    assert [r[:2] for r in counts[1:]] == [["W/O (K_s = 0)", str((runs.gain == 0).sum())],
                                           ["W (K_s = 50)", str((runs.gain == 50).sum())]]
    # the spec as submitted, pretty-printed; one caption per figure
    assert page.sections["spec"]["pre"] == [json.dumps(json.loads(spec_text), indent=2, sort_keys=True)]
    assert len(page.sections["distributions"]["captions"]) == 2
    assert "settling time, 2 % band [s]: histogram (left)" in page.sections["distributions"]["captions"][0]


def test_a_spec_name_is_text_not_markup(campaign, tmp_path):
    """The campaign's name is the user's: the page shows it, and it runs nothing."""
    out = tmp_path / "named"
    shutil.copytree(campaign, out)
    name = "<script>alert('x')</script> & <b>bold</b>"
    spec = json.loads((out / "spec.json").read_text())
    (out / "spec.json").write_text(json.dumps({**spec, "name": name}))
    text = build_report(out).read_text(encoding="utf-8")
    assert "<script" not in text and "<b>" not in text
    assert "&lt;script&gt;alert(" in text
    page = content(out / "report.html")
    assert page.title == name
    assert json.loads(page.sections["spec"]["pre"][0])["name"] == name
    check_html(text)
