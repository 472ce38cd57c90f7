"""A spec file that is not UTF-8 (Latin-1, binary) is one line naming the file and exit
2 from every command that reads a spec, never a traceback."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from servers import ROOT


@pytest.mark.parametrize("command", [["run", "--out", "OUT"], ["submit", "--server", "http://127.0.0.1:9"]])
def test_a_non_utf8_spec_file_is_exit_2_naming_the_file(tmp_path, command):
    spec = tmp_path / "latin1.toml"
    spec.write_bytes('name = "Düsseldorf"\nseed = 1\nn_samples = 4\n'.encode("latin-1"))
    args = [a.replace("OUT", str(tmp_path / "out")) for a in command]
    proc = subprocess.run([sys.executable, "-m", "gimbal_mc.service.cli", args[0], str(spec), *args[1:]], cwd=ROOT,
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")})
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and "latin1.toml" in proc.stderr and "UTF-8" in proc.stderr
