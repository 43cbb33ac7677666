"""The OpenAPI document is the service's contract: schemathesis runs every check (status codes,
response schemas, positive and negative data, authentication, stateful links) against the real
service, with and without API keys, and finds no failure."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from api.client.in_process import serve_in_background
from api.service.settings import Settings

EXAMPLES = 5  # per operation and phase (the coverage phase tries every boundary whatever this number)
# The run with keys checks what keys change (401s, the declared security scheme, ignored authentication)
# on every operation's examples and fuzzed requests; the stateful links are those of the run without keys.
# The coverage phase (every boundary of every operation: ~600 requests, 45 s here) runs in the slow tier.
RUNS = {"no keys": ((), "examples,fuzzing,stateful"), "with keys": (("a-key",), "examples,fuzzing"),
        "boundaries": ((), "coverage")}
REPO = Path(__file__).resolve().parents[1]
ERROR_OUT = "#/components/schemas/ErrorOut"


@pytest.mark.parametrize("run_name", ["no keys", "with keys", pytest.param("boundaries", marks=pytest.mark.learning)])
def test_schemathesis_finds_no_failure(trained_checkpoint, real_excerpt, tmp_path, run_name) -> None:
    keys, phases = RUNS[run_name]
    cli = shutil.which("schemathesis", path=str(Path(sys.executable).parent)) or shutil.which("schemathesis")
    if cli is None:
        pytest.skip("schemathesis is not installed (pip install 'lidartouch[dev]')")
    # The session's small checkpoint (64x192): /v1/depth is fuzzed through a real model. The data root holds
    # 3 frames of the real drive at its own path (the schema's example): the pose jobs and pose look-ups
    # that the fuzzing asks for there compute in a second.
    settings = Settings(data_root=real_excerpt(3), pose_cache=tmp_path / "poses.sqlite", checkpoint=trained_checkpoint,
                        job_workers=1, max_upload_mb=4, api_keys=keys)
    with serve_in_background(settings) as url:
        cmd = [cli, "--config-file", str(REPO / "schemathesis.toml"), "run", f"{url}/openapi.json", "--checks", "all",
               "--max-examples", str(EXAMPLES), "--seed", "5", "--workers", "1", "--no-shrink",
               "--request-timeout", "60", "--phases", phases, "--max-failures", "5"]
        if keys:
            cmd += ["-H", f"X-API-Key: {keys[0]}"]
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)  # its cache there
        assert httpx.get(f"{url}/healthz").status_code == 200
    tail = run.stdout[-4000:]
    assert run.returncode == 0, tail
    assert "generated" in tail and " passed" in tail and "failure" not in tail


def test_the_document_declares_what_the_service_does(tmp_path) -> None:
    from api.service.app import create_app

    open_doc = create_app(Settings()).openapi()
    keyed = create_app(Settings(api_keys=("k",))).openapi()
    assert "securitySchemes" not in open_doc["components"]
    assert all("security" not in op for item in open_doc["paths"].values() for op in item.values())
    assert keyed["paths"]["/v1/poses"]["get"]["security"] == [{"APIKeyHeader": []}]
    assert "401" in keyed["paths"]["/v1/poses"]["get"]["responses"]
    assert "security" not in keyed["paths"]["/healthz"]["get"]
    schemas = open_doc["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and set(schemas["ErrorOut"]["properties"]) == {"detail", "errors"}
    for item in open_doc["paths"].values():
        for op in item.values():
            for code, answer in op["responses"].items():
                if code.startswith("4"):
                    assert answer["content"]["application/json"]["schema"] == {"$ref": ERROR_OUT}
    body = schemas["Body_depth_v1_depth_post"]
    assert body["properties"]["scan"]["format"] == "binary" and "anyOf" not in body["properties"]["scan"]
    assert body["dependentRequired"]["scan"] == ["calib"]
    assert body["dependentSchemas"]["scan"]["properties"]["sparse_depth"] is False
