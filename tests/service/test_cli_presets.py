"""User data outside the install: a preset file in, calibrate's preset file out."""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path

from gimbal_mc.service.cli import main

SHIPPED = Path(str(resources.files("gimbal_mc.engine.presets"))) / "paper-fit.toml"


def _json(capsys) -> dict:
    return json.loads(capsys.readouterr().out)


def test_calibrate_refuses_to_overwrite_a_shipped_preset(capsys):
    before = SHIPPED.read_bytes()
    assert main(["calibrate", "--out", str(SHIPPED), "--maxiter", "1", "--popsize", "5"]) == 2
    err = capsys.readouterr().err
    assert "--out:" in err and "shipped presets" in err
    assert SHIPPED.read_bytes() == before


def test_calibrate_needs_an_out_file(capsys):
    assert main(["calibrate"]) == 2
    assert "--out" in capsys.readouterr().err


def test_a_preset_file_sets_parameters_and_model_options(tmp_path, capsys):
    text = SHIPPED.read_text()
    doc = tomllib.loads(text)
    k_t = doc["parameters"]["K_T"] * 1.1
    assert doc["options"]["derivative"] == "error"  # the file's own choice below differs from the default
    mine = text.replace(f'derivative = "{doc["options"]["derivative"]}"', 'derivative = "rate"')
    mine = mine.replace(f"K_T = {doc['parameters']['K_T']!r}", f"K_T = {k_t!r}")
    assert mine.count('derivative = "rate"') == 1 and f"K_T = {k_t!r}" in mine
    path = tmp_path / "mine.toml"
    path.write_text(mine)

    assert main(["simulate", "--preset", str(path), "--json", "--t-end", "40"]) == 0
    from_file = _json(capsys)
    assert main(["simulate", "--set", f"K_T={k_t!r}", "--set", "derivative=rate", "--json", "--t-end", "40"]) == 0
    by_hand = _json(capsys)
    assert from_file["parameters"]["K_T"] == k_t
    assert from_file["options"]["derivative"] == "rate"
    assert from_file == by_hand


def test_an_unreadable_preset_is_a_usage_error(tmp_path, capsys):
    assert main(["simulate", "--preset", str(tmp_path / "missing.toml")]) == 2
    err = capsys.readouterr().err
    assert "preset:" in err and "missing.toml" in err
    assert main(["simulate", "--preset", "nonesuch"]) == 2
    assert "preset .toml file" in capsys.readouterr().err


def test_the_studies_take_a_preset_file(tmp_path, capsys):
    text = SHIPPED.read_text()
    k_s = tomllib.loads(text)["parameters"]["K_s"]
    mine = text.replace(f"K_s = {k_s!r}", f"K_s = {k_s * 0.5!r}")
    assert mine != text
    path = tmp_path / "half-gain.toml"
    path.write_text(mine)
    assert main(["gain", "lq", "--preset", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["preset_K_s"] == k_s * 0.5
    assert main(["gain", "sweep", "--preset", str(path), "--samples", "2", "--gains", "0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["best_K_s"] == 0.0
    out = tmp_path / "validity"
    assert main(["validity", "--preset", str(path), "--samples", "2", "--levels", "5", "--gains", "0",
                 "--t-end", "20", "--out", str(out), "--quiet"]) == 0
    assert (out / "validity.parquet").exists()
    assert main(["gain", "lq", "--preset", str(tmp_path / "missing.toml")]) == 2
    assert "preset:" in capsys.readouterr().err
