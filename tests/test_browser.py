"""The browser app in headless Chromium (playwright-core driving Debian's chromium, WebGL by
SwiftShader) against the live service: frontend/e2e/upload.mjs (upload page, a reload in the
middle of the tus upload resumes it, the job page follows the job live, reports, artifacts, rerun,
cancel, jobs page) and frontend/e2e/viewer.mjs (the 3D viewer of a job run through every stage on a
generated orbit video with its exact cameras: canvas not blank, camera path drawn, set a scale,
measure, the frames that coloured a point, the screenshot button, GPU resources freed on leaving).

Set APADANA_UPDATE_DOCS_IMAGES=1 to copy the screenshots into docs/images/."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import REPO, Service, start_service, stop_service
from tests.fixtures import make_orbit_video, orbit_cameras

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
DOCS_IMAGES = REPO / "docs" / "images"
ORBIT_FRAMES = 24
# Keep the job small: carve a box around the cube of the orbit scene (1 m cube on the ground z = 0),
# cross-check with 8 of the frames.
ORBIT_OPTIONS = {
    "carve": {"resolution": 64, "box_min": [-1.0, -1.0, -0.1], "box_max": [1.0, 1.0, 1.3]},
    "crosscheck": {"max_images": 8},
}

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (make setup installs it)")
    if not (REPO / "frontend" / "dist" / "index.html").is_file():
        pytest.skip("frontend not built (make setup builds it)")
    data = tmp_path_factory.mktemp("browser-data")
    svc = start_service(data, "filesystem://")
    yield svc
    stop_service(svc.api, svc.worker)
    shutil.rmtree(data, ignore_errors=True)


def run_script(svc: Service, script: str, *args: str, timeout: float) -> dict[str, Any]:
    """Run a frontend/e2e script against the service; its last stdout line is its JSON result."""
    proc = subprocess.run(
        ["node", f"e2e/{script}", "--base-url", svc.url, *args],
        cwd=REPO / "frontend",
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        env={**svc.env, "CHROMIUM_PATH": CHROMIUM},
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def publish(shot: Path) -> None:
    """Refresh a screenshot shown in the docs (only when asked: the tree stays clean otherwise)."""
    assert shot.stat().st_size > 10_000, f"{shot.name} is suspiciously small"
    if os.environ.get("APADANA_UPDATE_DOCS_IMAGES"):
        DOCS_IMAGES.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, DOCS_IMAGES / shot.name)


def test_upload_resume_job_and_jobs_pages(live: Service, tmp_path: Path, small_video: Path) -> None:
    shots = tmp_path / "shots"
    seen = run_script(
        live, "upload.mjs", "--video", str(small_video), "--until", "track", "--shots", str(shots), timeout=150
    )
    size = small_video.stat().st_size
    # Refused before anything was sent, with a reason.
    assert "not a video" in seen["refused_message"]
    # The reload came mid-upload, and the upload went on from the server's offset: one upload.
    assert 0 < seen["uploaded_before_reload"] < size
    assert seen["pending_offset"] >= seen["uploaded_before_reload"]
    assert seen["resumed_from"] >= seen["uploaded_before_reload"]
    assert seen["upload_creations"] == 1
    assert seen["job_status"] == "succeeded"
    done = [s["name"] for s in seen["stages"] if s["status"] == "succeeded"]
    assert done == ["ingest", "track"]
    assert {"tracks-per-frame", "track-lengths"} <= set(seen["reports"])
    assert seen["track_json_status"] == 200 and seen["track_report_tracks"] > 50
    assert "reports/track.json" in seen["artifacts"] and "tracks/tracks.npz" in seen["artifacts"]
    assert seen["rerun"] == {"from": "track", "status": "succeeded"}
    # Cancelled from the page while the next stage ran; the page says so.
    assert seen["cancel"]["stage"] == "calibrate" and seen["cancel"]["status"] == "cancelled"
    assert "cancel" in seen["cancel"]["message"]
    assert seen["jobs_row_status"] == "cancelled"  # its last run
    assert seen["option_fields"] > 10  # the options form is generated from the stages' schemas
    for name in ("upload-page.png", "upload-progress.png", "job-page.png"):
        publish(shots / name)


def _par_file(path: Path, n: int) -> Path:
    """The orbit video's exact cameras as a Middlebury par file (frame names of the ingest stage)."""
    lines = [str(n)]
    for i, (K, R, t) in enumerate(orbit_cameras(n)):
        values = [*K.ravel(), *R.ravel(), *t]
        lines.append(" ".join([f"frame_{i + 1:05d}.png", *(repr(float(v)) for v in values)]))
    path.write_text("\n".join(lines) + "\n")
    return path


def _visible_in(point: np.ndarray, k: int) -> bool:
    """Whether the world point projects inside frame ``k`` of the orbit (exact cameras)."""
    K, R, t = orbit_cameras(ORBIT_FRAMES)[k]
    x = K @ (R @ point + t)
    u, v = x[:2] / x[2]
    return bool(x[2] > 0 and 0 <= u < 480 and 0 <= v < 360)


def test_viewer_of_a_finished_job(live: Service, tmp_path: Path) -> None:
    if importlib.util.find_spec("worker.pipeline.export") is None:
        pytest.skip("the export stage is not written yet: no mesh for the viewer")
    video = make_orbit_video(tmp_path / "orbit.mp4", frames=ORBIT_FRAMES)
    par = _par_file(tmp_path / "orbit_par.txt", ORBIT_FRAMES)
    with live.client() as c, video.open("rb") as v, par.open("rb") as p:
        r = c.post(
            "/api/v1/jobs",
            files=[("file", ("orbit.mp4", v, "video/mp4")), ("cameras", ("orbit_par.txt", p, "text/plain"))],
            data={"options": json.dumps(ORBIT_OPTIONS)},
        )
    assert r.status_code == 201, r.text
    job = live.wait_job(r.json()["id"], timeout=150)
    assert job["status"] == "succeeded", job.get("error")

    shot, job_shot, jobs_shot = (tmp_path / n for n in ("viewer-page.png", "job-page-full.png", "jobs-page.png"))
    seen = run_script(
        live,
        "viewer.mjs",
        "--job",
        str(job["id"]),
        "--screenshot",
        str(shot),
        "--job-shot",
        str(job_shot),
        "--jobs-shot",
        str(jobs_shot),
        "--distance",
        "2.5",
        timeout=120,
    )
    # The job page draws the reports of every stage that has one.
    assert {"tracks-per-frame", "track-lengths", "exposure", "carve-sweeps", "crosscheck"} <= set(seen["reports"])
    stages: list[dict[str, Any]] = job["stages"]  # type: ignore[assignment]
    refined = "offset_histogram" in next(s for s in stages if s["name"] == "mesh")["metrics"]["refine"]
    assert ("mesh-refine" in seen["reports"]) == refined  # the refinement's histogram when it ran
    # Streamed: the Draco mesh arrived whole, all faces of the export report.
    export = next(s for s in stages if s["name"] == "export")["metrics"]
    assert seen["mesh_faces"] == export["faces"]
    assert seen["mesh_bytes"] == export["files"]["mesh/mesh_draco.glb"]
    assert seen["cameras"] == ORBIT_FRAMES
    # Not blank, and the camera path is on screen (hiding it changes pixels).
    assert seen["canvas"]["variance"] > 20 and seen["canvas"]["covered"] > 0.02
    assert seen["camera_pixels"] > 0.0005
    # The scale the job stored turns model lengths into metres, in the measurement as well.
    scale = seen["scale"]
    assert scale["factor"] == pytest.approx(2.5 / scale["model_length"], rel=1e-9)
    assert scale["after_reload"] == pytest.approx(scale["factor"], rel=1e-12)
    m = seen["measure"]
    assert m["unit"] == "m" and m["shown"] == pytest.approx(m["model_length"] * scale["factor"], abs=6e-4)
    with live.client() as c:
        stored = c.get(f"/api/v1/jobs/{job['id']}").json()["scale"]
    assert stored["factor"] == pytest.approx(scale["factor"], rel=1e-12) and stored["unit"] == "m"
    # The frames said to have coloured the clicked point do see it (exact cameras), best first.
    frames = [c["frame"] for c in seen["contributors"]]
    assert frames and all(_visible_in(np.array(seen["inspected_point"]), k) for k in frames)
    # The screenshot button downloads a PNG of the view.
    assert seen["screenshot_button"]["png"] and seen["screenshot_button"]["bytes"] > 10_000
    # Leaving the viewer freed every geometry and texture.
    assert seen["disposal"] == {"geometries": 0, "textures": 0}
    for image in (shot, job_shot, jobs_shot):  # the jobs page with both tests' jobs
        publish(image)


def test_sign_in_page_with_accounts_on(tmp_path: Path, small_video: Path) -> None:
    """With APADANA_AUTH=true the page asks for a token, refuses a wrong one, signs in with an
    httpOnly cookie, lists only that user's jobs, and signs out."""
    from tests.test_auth import bearer, create_user

    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (make setup installs it)")
    data = tmp_path / "data"
    alice, bob = create_user(data, "alice"), create_user(data, "bob")
    svc = start_service(data, "filesystem://", {"APADANA_AUTH": "true"})
    try:
        ids = {}
        with svc.client() as c:
            for name, token in (("alice", alice), ("bob", bob)):
                with small_video.open("rb") as fh:
                    r = c.post(
                        "/api/v1/jobs",
                        files={"file": ("clip.mp4", fh)},
                        data={"until": "ingest"},
                        headers=bearer(token),
                    )
                assert r.status_code == 201, r.text
                ids[name] = r.json()["id"]
        seen = run_script(svc, "signin.mjs", "--token", alice, "--shot", str(tmp_path / "signin-page.png"), timeout=90)
    finally:
        stop_service(svc.api, svc.worker)
    assert seen["upload_hidden_before"] and seen["upload_shown_after"]
    assert "unknown" in seen["wrong_token_message"]
    assert seen["cookie"] == [{"name": seen["cookie"][0]["name"], "httpOnly": True, "sameSite": "Strict"}]
    assert seen["cookie_visible_to_page"] == ""
    assert seen["jobs_listed"] == [ids["alice"]]
    assert seen["signed_out"]
    publish(tmp_path / "signin-page.png")
