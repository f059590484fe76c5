"""The ``apadana`` console script, run as a user would."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.conftest import REPO, Service
from worker.pipeline.workspace import Workspace, read_json


def apadana(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "worker.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env=env,
    )


def test_stages_lists_the_registry() -> None:
    out = apadana("stages")
    assert out.returncode == 0
    assert "ingest" in out.stdout and "track" in out.stdout


def test_run_then_stage_then_rerun_skips(tmp_path: Path, small_video: Path) -> None:
    ws = Workspace(tmp_path / "job")
    args = ("run", str(small_video), "--out", str(ws.root), "--until", "track")
    options = ("--options", json.dumps({"track": {"max_features": 120}}))
    out = apadana(*args, *options)
    assert out.returncode == 0, out.stderr
    assert read_json(ws.report_path("track"))["config"]["max_features"] == 120
    again = apadana(*args, *options)
    assert again.returncode == 0 and again.stderr.count("skipped") == 2, again.stderr
    one = apadana("stage", "track", str(ws.root))
    assert one.returncode == 0, one.stderr
    assert read_json(ws.report_path("track"))["config"]["max_features"] == 300


def test_run_refuses_bad_input_and_stage_names(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mp4"
    bad.write_text("not a video")
    out = apadana("run", str(bad), "--out", str(tmp_path / "job"))
    assert out.returncode == 2 and "unsupported" in out.stderr
    assert not (tmp_path / "job" / "input").exists()
    assert apadana("stage", "carve-everything", str(tmp_path)).returncode == 2


def test_submit_waits_for_the_job(service: Service, small_video: Path) -> None:
    out = apadana("submit", str(small_video), "--server", service.url, "--until", "ingest", "--wait")
    assert out.returncode == 0, out.stderr
    job_id = out.stdout.strip().splitlines()[-1]
    job = service.wait_job(job_id)
    assert job["status"] == "succeeded" and job["stages"][1]["status"] == "pending"  # type: ignore[index]


def test_provenance_reruns_to_the_same_outputs(tmp_path: Path, small_video: Path) -> None:
    first = Workspace(tmp_path / "first")
    options = json.dumps({"ingest": {"stride": 2}, "track": {"max_features": 150}})
    assert (
        apadana("run", str(small_video), "--out", str(first.root), "--until", "track", "--options", options).returncode
        == 0
    )
    record = read_json(first.root / "provenance.json")
    inputs = {f["path"]: f for f in record["inputs"]}
    assert len(inputs["input/video.mp4"]["sha256"]) == 64
    assert record["video"]["codec"] and record["frames_used"] == list(range(1, 31, 2))
    assert record["options"]["ingest"]["stride"] == 2 and record["options"]["track"]["max_features"] == 150
    assert record["software"]["numpy"] and record["host"]["cpus"]
    assert set(record["timings_s"]) == {"ingest", "track"}
    second = Workspace(tmp_path / "second")
    out = apadana(
        "run",
        str(small_video),
        "--out",
        str(second.root),
        "--until",
        "track",
        "--options-file",
        str(first.root / "provenance.json"),
    )
    assert out.returncode == 0, out.stderr
    for rel in ("tracks/tracks.npz", "frames/index.json", "frames/frame_00029.png"):
        assert (first.root / rel).read_bytes() == (second.root / rel).read_bytes(), rel
