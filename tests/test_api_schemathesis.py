"""Property-based requests generated from the OpenAPI schema (schemathesis) never get a 5xx."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from api.service.client_demo import serve_in_background
from api.service.settings import Settings

EXAMPLES = 20  # per operation and phase: the run stays well under a minute on two cores


def _checkpoint(request) -> Path | None:
    """The session's trained checkpoint when tests/conftest.py provides one (then /v1/depth is fuzzed too)."""
    try:
        return request.getfixturevalue("trained_checkpoint")
    except pytest.FixtureLookupError:
        return None


def test_schemathesis_finds_no_server_error(request, data_root, tmp_path) -> None:
    cli = shutil.which("schemathesis", path=str(Path(sys.executable).parent)) or shutil.which("schemathesis")
    if cli is None:
        pytest.skip("schemathesis is not installed (pip install 'lidartouch[dev]')")
    checkpoint = _checkpoint(request)
    settings = Settings(data_root=data_root, pose_cache=tmp_path / "poses.sqlite", checkpoint=checkpoint,
                        job_workers=1, max_upload_mb=4)
    with serve_in_background(settings) as url:
        cmd = [cli, "run", f"{url}/openapi.json", "--checks", "not_a_server_error", "--max-examples", str(EXAMPLES),
               "--seed", "5", "--workers", "1", "--no-shrink", "--request-timeout", "60",
               "--phases", "examples,coverage,fuzzing,stateful", "--max-failures", "5"]
        if checkpoint is None:
            cmd += ["--exclude-path", "/v1/depth"]
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path)  # its cache there
        assert httpx.get(f"{url}/healthz").status_code == 200
    tail = run.stdout[-4000:]
    assert run.returncode == 0, tail
    assert "generated" in tail and " passed" in tail
