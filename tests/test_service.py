"""The running service end to end: real uvicorn API, real Celery worker, over the embedded
broker and over Redis (the ``service`` fixture runs every test here on both)."""

from __future__ import annotations

import base64
import json
import socket
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx

from tests.conftest import Service

TUS = {"Tus-Resumable": "1.0.0"}


def tus_create(c: httpx.Client, length: int, name: str = "clip.mp4") -> str:
    meta = f"filename {base64.b64encode(name.encode()).decode()}"
    r = c.post("/api/v1/uploads", headers={**TUS, "Upload-Length": str(length), "Upload-Metadata": meta})
    assert r.status_code == 201, r.text
    return r.headers["Location"]


def tus_patch(c: httpx.Client, location: str, offset: int, data: bytes) -> httpx.Response:
    return c.patch(
        location,
        content=data,
        headers={**TUS, "Upload-Offset": str(offset), "Content-Type": "application/offset+octet-stream"},
    )


def upload(c: httpx.Client, path: Path, chunk: int = 64 << 10) -> str:
    data = path.read_bytes()
    location = tus_create(c, len(data), path.name)
    for offset in range(0, len(data), chunk):
        r = tus_patch(c, location, offset, data[offset : offset + chunk])
        assert r.status_code == 204, r.text
        assert int(r.headers["Upload-Offset"]) == min(offset + chunk, len(data))
    return location.rsplit("/", 1)[-1]


def sse_events(svc: Service, job_id: str, timeout: float = 120) -> list[tuple[str, dict[str, object]]]:
    events: list[tuple[str, dict[str, object]]] = []
    with httpx.stream("GET", f"{svc.url}/api/v1/jobs/{job_id}/events", timeout=timeout) as resp:
        assert resp.status_code == 200
        assert resp.headers["content-type"].startswith("text/event-stream")
        name = ""
        for line in resp.iter_lines():
            if line.startswith("event:"):
                name = line.split(":", 1)[1].strip()
            elif line.startswith("data:"):
                events.append((name, json.loads(line.split(":", 1)[1])))
                if name == "end":
                    break
    return events


def test_tus_upload_to_finished_track_with_artifacts(service: Service, small_video: Path) -> None:
    with service.client() as c:
        options = c.options("/api/v1/uploads")
        assert options.headers["Tus-Version"] == "1.0.0"
        assert "creation" in options.headers["Tus-Extension"]
        upload_id = upload(c, small_video)
        r = c.post(
            "/api/v1/jobs", json={"upload_id": upload_id, "options": {"track": {"max_features": 150}}, "until": "track"}
        )
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        assert r.json()["input_info"]["frame_count"] == 30
    events = sse_events(service, job_id)
    assert events[-1][0] == "end"
    progress = [float(e["progress"]) for _, e in events]  # type: ignore[arg-type]
    assert progress == sorted(progress), "progress went backwards"
    job = events[-1][1]
    assert job["status"] == "succeeded", job
    assert job["progress"] == 1.0
    stages = {s["name"]: s for s in job["stages"]}  # type: ignore[attr-defined]
    assert stages["ingest"]["metrics"]["kept"] == 30
    assert stages["track"]["metrics"]["tracks"] > 50
    assert stages["ingest"]["wall_time_s"] > 0 and stages["track"]["wall_time_s"] > 0
    assert {s["status"] for name, s in stages.items() if name not in ("ingest", "track")} == {"pending"}
    with service.client() as c:
        arts = {a["path"]: a for a in c.get(f"/api/v1/jobs/{job_id}/artifacts").json()}
        assert {"reports/ingest.json", "reports/track.json", "tracks/tracks.npz", "frames/index.json"} <= set(arts)
        report = c.get(arts["reports/track.json"]["url"]).json()
        assert report["stage"] == "track"
        full = c.get(arts["tracks/tracks.npz"]["url"]).content
        part = c.get(arts["tracks/tracks.npz"]["url"], headers={"Range": "bytes=10-109"})
        assert part.status_code == 206
        assert part.content == full[10:110]
        assert c.get(f"/api/v1/jobs/{job_id}/artifacts/../../apadana.db").status_code == 404
        # the upload is consumed: a second job from it is refused
        assert c.post("/api/v1/jobs", json={"upload_id": upload_id}).status_code == 409


def test_interrupted_patch_resumes(service: Service, small_video: Path) -> None:
    data = small_video.read_bytes()
    with service.client() as c:
        location = tus_create(c, len(data))
    url = urlparse(service.url)
    half = len(data) // 2
    with socket.create_connection((url.hostname, url.port)) as sock:  # type: ignore[arg-type]
        head = (
            f"PATCH {location} HTTP/1.1\r\nHost: {url.netloc}\r\nTus-Resumable: 1.0.0\r\n"
            f"Upload-Offset: 0\r\nContent-Type: application/offset+octet-stream\r\n"
            f"Content-Length: {len(data)}\r\n\r\n"
        ).encode()
        sock.sendall(head + data[:half])
        time.sleep(0.5)
    with service.client() as c:
        deadline = time.monotonic() + 10
        offset = 0
        while time.monotonic() < deadline:
            offset = int(c.head(location, headers=TUS).headers["Upload-Offset"])
            if offset:
                break
            time.sleep(0.2)
        assert 0 < offset <= half, offset
        assert tus_patch(c, location, offset + 1, data[offset + 1 :]).status_code == 409
        r = tus_patch(c, location, offset, data[offset:])
        assert r.status_code == 204 and int(r.headers["Upload-Offset"]) == len(data)
        upload_id = location.rsplit("/", 1)[-1]
        job = c.post("/api/v1/jobs", json={"upload_id": upload_id, "until": "ingest"}).json()
    done = service.wait_job(job["id"])
    assert done["status"] == "succeeded", done
    assert service.data.joinpath("jobs", job["id"], "input", "video.mp4").read_bytes() == data


def test_multipart_rerun_cancel_delete(service: Service, small_video: Path) -> None:
    with service.client() as c:
        with small_video.open("rb") as fh:
            r = c.post(
                "/api/v1/jobs",
                files={"file": ("clip.mp4", fh, "video/mp4")},
                data={"options": json.dumps({"ingest": {"stride": 2}}), "until": "ingest"},
            )
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        job = service.wait_job(job_id)
        assert job["status"] == "succeeded"
        assert job["stages"][0]["metrics"]["kept"] == 15  # type: ignore[index]
        assert job["stages"][1]["status"] == "pending"  # type: ignore[index]
        # rerun from track: ingest is kept, track runs
        r = c.post(f"/api/v1/jobs/{job_id}/rerun", json={"from_stage": "track", "until": "track"})
        assert r.status_code == 200, r.text
        job = service.wait_job(job_id)
        statuses = [s["status"] for s in job["stages"]]  # type: ignore[attr-defined]
        assert statuses[:2] == ["succeeded", "succeeded"] and set(statuses[2:]) == {"pending"}, statuses
        # rerun everything with the same options: the worker finds ingest up to date and skips it
        c.post(f"/api/v1/jobs/{job_id}/rerun", json={"from_stage": "ingest", "until": "track"})
        job = service.wait_job(job_id)
        assert [s["status"] for s in job["stages"]][:2] == ["skipped", "skipped"]  # type: ignore[attr-defined]
        assert c.post(f"/api/v1/jobs/{job_id}/rerun", json={"from_stage": "nope"}).status_code == 422
        # cancel a job right after creation: it must end cancelled, not succeeded
        with small_video.open("rb") as fh:
            other = c.post("/api/v1/jobs", files={"file": ("clip.mp4", fh)}).json()["id"]
        assert c.post(f"/api/v1/jobs/{other}/cancel").status_code == 200
        assert service.wait_job(other)["status"] == "cancelled"
        listed = [j["id"] for j in c.get("/api/v1/jobs").json()]
        assert job_id in listed and other in listed
        assert c.delete(f"/api/v1/jobs/{job_id}").status_code == 204
        assert c.get(f"/api/v1/jobs/{job_id}").status_code == 404
        assert not (service.data / "jobs" / job_id).exists()


def test_cancel_stops_a_running_stage(service: Service, tmp_path: Path) -> None:
    from tests.fixtures import make_textured_video

    video = make_textured_video(tmp_path / "long.mp4", frames=240)
    with service.client() as c:
        with video.open("rb") as fh:
            job_id = c.post("/api/v1/jobs", files={"file": ("long.mp4", fh)}, data={"until": "track"}).json()["id"]
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            job = c.get(f"/api/v1/jobs/{job_id}").json()
            if job["stage"] == "track" and job["status"] == "running":
                break
            time.sleep(0.1)
        assert job["stage"] == "track", job
        t0 = time.monotonic()
        c.post(f"/api/v1/jobs/{job_id}/cancel")
    job = service.wait_job(job_id, timeout=30)
    assert job["status"] == "cancelled", job
    assert time.monotonic() - t0 < 5, "cancel took too long"
    assert [s["status"] for s in job["stages"]][:2] == ["succeeded", "cancelled"]  # type: ignore[attr-defined]
    ws = service.data / "jobs" / job_id
    assert not (ws / "tracks").exists() and not (ws / ".staging" / "track").exists()
    assert (ws / "frames" / "index.json").is_file()


def test_several_images_with_known_cameras(service: Service, tmp_path: Path) -> None:
    """Several image files in one multipart request form an image set (natural name order), and a
    Middlebury par file travels with them as known cameras."""
    import cv2

    from tests.fixtures import render_orbit

    frames, cams = render_orbit(4, size=(160, 120))
    names = ["view10.png", "view2.png", "view1.png", "view3.png"]
    parts = [
        ("file", (n, cv2.imencode(".png", f)[1].tobytes(), "image/png")) for n, f in zip(names, frames, strict=True)
    ]
    par = "4\n" + "".join(
        f"{n} " + " ".join(f"{v:.9g}" for v in (*K.ravel(), *R.ravel(), *t)) + "\n"
        for n, (K, R, t) in zip(names, cams, strict=True)
    )
    parts.append(("cameras", ("cams_par.txt", par.encode(), "text/plain")))
    with service.client() as c:
        r = c.post("/api/v1/jobs", files=parts, data={"until": "ingest"})
        assert r.status_code == 201, r.text
        job = service.wait_job(r.json()["id"])
    assert job["status"] == "succeeded", job
    ws = service.data / "jobs" / str(job["id"])
    index = json.loads((ws / "frames" / "index.json").read_text())
    assert [f["name"] for f in index["frames"]] == ["view1.png", "view2.png", "view3.png", "view10.png"]
    assert (ws / "input" / "cameras" / "cameras_par.txt").read_text() == par


def test_viewer_manifest_scale_and_caching(service: Service, small_video: Path) -> None:
    with service.client() as c, small_video.open("rb") as fh:
        job_id = c.post("/api/v1/jobs", files={"file": ("clip.mp4", fh)}, data={"until": "ingest"}).json()["id"]
    service.wait_job(job_id)
    with service.client() as c:
        manifest = c.get(f"/api/v1/jobs/{job_id}/viewer").json()
        assert manifest == {
            "mesh": None,
            "mesh_coarse": None,
            "cameras": None,
            "points": None,
            "scale": None,
            "faces": None,
        }
        r = c.put(f"/api/v1/jobs/{job_id}/scale", json={"a": [0, 0, 0], "b": [0, 0, 2], "distance": 1.5, "unit": "m"})
        assert r.status_code == 200, r.text
        assert r.json()["scale"]["factor"] == 0.75
        assert c.get(f"/api/v1/jobs/{job_id}/viewer").json()["scale"]["unit"] == "m"
        bad = c.put(f"/api/v1/jobs/{job_id}/scale", json={"a": [1, 1, 1], "b": [1, 1, 1], "distance": 1})
        assert bad.status_code == 422
        assert (
            c.put(f"/api/v1/jobs/{job_id}/scale", json={"a": [0, 0, 0], "b": [1, 0, 0], "distance": -1}).status_code
            == 422
        )
        assert c.get(f"/api/v1/jobs/{job_id}/vertices/0/contributors").status_code == 404
        url = f"/api/v1/jobs/{job_id}/artifacts/reports/ingest.json"
        first = c.get(url)
        assert first.headers["cache-control"] == "private, no-cache"
        again = c.get(url, headers={"If-None-Match": first.headers["etag"]})
        assert again.status_code == 304 and again.content == b""
