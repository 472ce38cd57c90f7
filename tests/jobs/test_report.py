"""The campaign report: self-contained, well-formed, NaN-safe, reproducible; the CLI rebuilds it."""

import base64
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gimbal_mc.jobs.report import build_report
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
