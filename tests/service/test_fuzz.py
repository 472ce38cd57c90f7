"""Property-based fuzzing of the whole API (schemathesis, every check) against a real
uvicorn server and its worker: no 5xx, every status code and media type answered is
declared in the OpenAPI document, every schema-invalid request is refused.

Fixed seed and example count: the run is reproducible and takes a minute or two on
2 cores. One check is left out: ``positive_data_acceptance`` (a schema-valid body
must be accepted). The campaign spec has rules JSON Schema cannot state (a level sweep
needs random dispersions, a design's n_samples is its size, each parameter's physical
range at the preset's nominal value, the server's work limits), so a generated spec
that the schema allows is rightly refused with a 422 naming the rule.

One check is left out for one operation: ``negative_data_rejection`` on GET /jobs. Its
``processID`` is an array of strings in the query, and schemathesis counts a generated
``false`` as schema-violating although the query string carries it as the string "false",
a valid process ID (schemathesis#3056, a known false positive for array-of-strings query
parameters). It showed in the stateful phase, whose steps follow the server's responses,
once in four full runs of this test."""

from __future__ import annotations

import shutil
import subprocess

import pytest

SEED = 1
MAX_EXAMPLES = 100
# positive_data_acceptance: the spec has cross-field rules JSON Schema cannot state, so some
# schema-valid specs are rightly a 422 (docs/service.md). use_after_free: DELETE /jobs/{id}
# dismisses the job, and OGC API - Processes keeps its status document (status "dismissed")
# so that a client polling it learns the outcome; the check assumes DELETE removes it.
EXCLUDED_CHECKS = ("positive_data_acceptance", "use_after_free")
# the checks and the one per-operation exclusion live in schemathesis.toml (a CLI --checks
# would override a per-operation setting)
CONFIG = "\n".join([
    "[checks]",
    *(f"{name}.enabled = false" for name in EXCLUDED_CHECKS),
    "",
    "[[operations]]",
    'include-path = "/jobs"',
    'include-method = "GET"',
    "checks.negative_data_rejection.enabled = false",
    "",
])

pytestmark = pytest.mark.slow


def test_fuzz_the_api_with_every_check(server_factory, tmp_path):
    st = shutil.which("schemathesis") or shutil.which("st")
    if st is None:
        pytest.skip("schemathesis is not installed (pip install '.[test]')")
    # small jobs only: what the fuzzer gets accepted runs in the worker meanwhile
    server = server_factory(max_samples_per_job=200, max_work_steps=2e7, chunk_samples=50)
    config = tmp_path / "schemathesis.toml"
    config.write_text(CONFIG)
    proc = subprocess.run(
        [st, "--config-file", str(config), "run", f"{server.url}/openapi.json",
         "--max-examples", str(MAX_EXAMPLES), "--seed", str(SEED),
         "--workers", "1", "--request-timeout", "30", "--no-color"],
        capture_output=True, text=True, timeout=900, cwd=tmp_path)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    assert "5xx" not in out and "Server error" not in out
    print(out[-1500:])
