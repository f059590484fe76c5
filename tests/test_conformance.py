"""API conformance: schemathesis fuzzes every operation of the live service's OpenAPI spec
(a bounded run) and must find no server error and no response that breaks the spec (status code,
content type, body schema). A real job and a real upload are made first and their ids handed to
schemathesis, so the fuzzing reaches past the 404s into each route's own logic."""

from __future__ import annotations

import base64
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import Service, start_service, stop_service

CHECKS = "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance"


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    data = tmp_path_factory.mktemp("data-conformance")
    svc = start_service(data, "filesystem://")
    yield svc
    stop_service(svc.api, svc.worker)
    shutil.rmtree(data, ignore_errors=True)


def test_schemathesis_finds_no_server_error_or_schema_violation(
    live: Service, small_video: Path, tmp_path: Path
) -> None:
    with live.client() as c, small_video.open("rb") as fh:
        # a fuzzed rerun runs the later stages on this clip: keep them small
        options = '{"carve": {"resolution": 32}}'
        job = c.post(
            "/api/v1/jobs", files={"file": ("clip.mp4", fh)}, data={"until": "ingest", "options": options}
        ).json()
        live.wait_job(job["id"])
        meta = f"filename {base64.b64encode(b'part.mp4').decode()}"
        r = c.post(
            "/api/v1/uploads", headers={"Tus-Resumable": "1.0.0", "Upload-Length": "100", "Upload-Metadata": meta}
        )
        assert r.status_code == 201, r.text
        upload_id = r.headers["Location"].rsplit("/", 1)[-1]
    config = tmp_path / "schemathesis.toml"
    config.write_text(
        f'[generation]\nmax-examples = 12\n\n[parameters]\njob_id = "{job["id"]}"\nupload_id = "{upload_id}"\npath = "reports/ingest.json"\n'
    )
    cli = Path(sys.executable).with_name("schemathesis")
    proc = subprocess.run(
        [
            str(cli),
            "--config-file",
            str(config),
            "run",
            f"{live.url}/openapi.json",
            "--checks",
            CHECKS,
            "--workers",
            "1",
            "--seed",
            "20261215",
            "--suppress-health-check",
            "filter_too_much",
            "--request-timeout",
            "30",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    assert "generated" in out and " failed" not in out.split("Test cases:")[-1].splitlines()[1], out[-3000:]
