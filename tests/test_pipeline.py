"""The stage machinery and the ingest stage, called directly (as the CLI and the worker do)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures import make_textured_video, render_frames, write_images, zip_folder
from worker.pipeline.configs import IngestConfig, JobOptions
from worker.pipeline.ingest import deinterlace
from worker.pipeline.inputs import InputError, check_zip, import_source, natural_key, sniff
from worker.pipeline.registry import STAGE_NAMES, STAGES, overall_progress, stage_slice
from worker.pipeline.runner import StageError, run_stage
from worker.pipeline.workspace import Workspace, read_json


def test_sniff_by_content() -> None:
    assert sniff(b"\x00\x00\x00\x18ftypmp42") == "mp4"
    assert sniff(b"\x00\x00\x00\x14ftypqt  ") == "mov"
    assert sniff(b"RIFF\x00\x00\x00\x00AVI LIST") == "avi"
    assert sniff(b"\x1a\x45\xdf\xa3\x01") == "mkv"
    assert sniff(b"\x89PNG\r\n\x1a\n") == "png"
    assert sniff(b"PK\x03\x04") == "zip"
    assert sniff(b"hello world, not media") is None


def test_natural_order() -> None:
    names = ["img10.png", "img2.png", "IMG1.png"]
    assert sorted(names, key=natural_key) == ["IMG1.png", "img2.png", "img10.png"]


def test_zip_entries_checked_before_extraction(tmp_path: Path) -> None:
    path = tmp_path / "x.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("ok.png", b"\x89PNG\r\n\x1a\n" + b"0" * 64)
        info = zipfile.ZipInfo("link.png")
        info.external_attr = 0o120777 << 16
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(InputError, match="link"):
        check_zip(path)


def test_image_set_natural_order_and_dedup(tmp_path: Path) -> None:
    frames = render_frames(4, (96, 64))
    names = ["view10.png", "view2.png", "view1.png", "view3.png"]
    # view3 repeats view2's pixels: an exact duplicate that ingest drops
    frames[3] = frames[1].copy()
    folder = write_images(tmp_path / "set", frames, names)
    ws = Workspace(tmp_path / "job")
    import_source(zip_folder(folder, tmp_path / "set.zip"), ws.input_dir)
    manifest = read_json(ws.input_dir / "manifest.json")
    assert [m["name"] for m in manifest["images"]] == ["view1.png", "view2.png", "view3.png", "view10.png"]
    result = run_stage(ws.root, "ingest")
    index = read_json(ws.frames_dir / "index.json")
    assert index["source"] == "images"
    assert [f["name"] for f in index["frames"]] == ["view1.png", "view2.png", "view10.png"]
    assert result.report["dropped_duplicates"] == 1


def test_ingest_video_stride_and_report(tmp_path: Path, small_video: Path) -> None:
    ws = Workspace(tmp_path / "job")
    import_source(small_video, ws.input_dir)
    options = JobOptions(ingest=IngestConfig(stride=3, max_frames=8))
    result = run_stage(ws.root, "ingest", options)
    index = read_json(ws.frames_dir / "index.json")
    numbers = [f["frame_number"] for f in index["frames"]]
    assert numbers == [1, 4, 7, 10, 13, 16, 19, 22]
    assert all((ws.frames_dir / f["file"]).is_file() for f in index["frames"])
    assert index["frames"][1]["time_s"] == pytest.approx(3 / 15)
    assert result.report["probe"]["width"] == 320 and result.report["probe"]["fps"] == 15
    assert len(result.report["blur"]["per_frame"]) == 8
    assert ws.report_path("ingest").is_file()
    # decoded pixels match the rendered ones up to MPEG-4 compression
    import cv2

    decoded = cv2.imread(str(ws.frames_dir / "frame_00004.png"))
    assert np.abs(decoded.astype(int) - render_frames(4, (320, 240))[3].astype(int)).mean() < 6


def test_idempotent_skip_and_rerun_on_change(tmp_path: Path, small_video: Path) -> None:
    ws = Workspace(tmp_path / "job")
    import_source(small_video, ws.input_dir)
    first = run_stage(ws.root, "ingest")
    assert not first.skipped
    again = run_stage(ws.root, "ingest")
    assert again.skipped and again.report["key"] == first.report["key"]
    changed = run_stage(ws.root, "ingest", JobOptions(ingest=IngestConfig(stride=2)))
    assert not changed.skipped and changed.report["kept"] == 15
    saved = json.loads(ws.config_path("ingest").read_text())
    assert saved["config"]["stride"] == 2 and saved["key"] == changed.report["key"]


def test_failed_stage_keeps_previous_outputs(tmp_path: Path, small_video: Path) -> None:
    ws = Workspace(tmp_path / "job")
    import_source(small_video, ws.input_dir)
    run_stage(ws.root, "ingest")
    before = sorted(p.name for p in ws.frames_dir.iterdir())
    # an oversize limit makes the stage refuse: the earlier frames must stay untouched
    with pytest.raises(StageError, match="exceed"):
        run_stage(ws.root, "ingest", JobOptions(ingest=IngestConfig(max_pixels=100)))
    assert sorted(p.name for p in ws.frames_dir.iterdir()) == before
    assert not ws.staging_dir("ingest").exists()


def test_a_frame_that_cannot_be_written_fails_the_stage_cleanly(
    tmp_path: Path, small_video: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The PNG writes run in a thread pool: a write that fails (a full disk) surfaces as the
    stage's error, and the earlier frames stay as they were."""
    import cv2

    import worker.pipeline.ingest as ingest

    ws = Workspace(tmp_path / "job")
    import_source(small_video, ws.input_dir)
    run_stage(ws.root, "ingest")
    before = sorted(p.name for p in ws.frames_dir.iterdir())
    real = cv2.imwrite

    def failing(path: str, image: np.ndarray, params: list[int]) -> bool:
        return False if path.endswith("frame_00003.png") else bool(real(path, image, params))

    monkeypatch.setattr(ingest.cv2, "imwrite", failing)
    with pytest.raises(StageError, match=r"could not write frame_00003\.png"):
        run_stage(ws.root, "ingest", JobOptions(ingest=IngestConfig(stride=1, max_frames=20)))
    assert sorted(p.name for p in ws.frames_dir.iterdir()) == before
    assert not ws.staging_dir("ingest").exists()


def test_truncated_video_fails_clearly(tmp_path: Path) -> None:
    video = make_textured_video(tmp_path / "v.mp4", frames=10)
    ws = Workspace(tmp_path / "job")
    import_source(video, ws.input_dir)
    data = ws.input_video().read_bytes()  # type: ignore[union-attr]
    ws.input_video().write_bytes(data[: len(data) // 4])  # type: ignore[union-attr]
    with pytest.raises(StageError):
        run_stage(ws.root, "ingest")


def test_deinterlace_modes() -> None:
    frame = np.zeros((6, 4, 3), np.uint8)
    frame[0::2] = 200  # even field bright, odd field dark: combing
    blend = deinterlace(frame, "blend")
    assert np.all(blend[:-1] == 100)
    discard = deinterlace(frame, "discard")
    assert np.all(discard[:-1] == 200)  # odd lines interpolated from the even field
    assert deinterlace(frame, "none") is frame


def test_registry_order_and_progress() -> None:
    assert STAGE_NAMES[:2] == ("ingest", "track")
    assert [s.name for s in stage_slice("track")] == list(STAGE_NAMES[1:])
    with pytest.raises(ValueError):
        stage_slice("track", "ingest")
    assert STAGE_NAMES == (
        "ingest",
        "track",
        "calibrate",
        "crosscheck",
        "exposure",
        "carve",
        "mesh",
        "colour",
        "export",
    )
    total = sum(s.weight for s in STAGES)
    assert overall_progress([], "ingest", 0.5) == pytest.approx(0.5 * STAGES[0].weight / total)
    assert overall_progress(["ingest", "track"], None, 0) == pytest.approx(
        (STAGES[0].weight + STAGES[1].weight) / total
    )
    assert overall_progress(list(STAGE_NAMES), None, 0) == 1.0
    for stage in STAGES:  # every stage's inputs come from the job's input or an earlier stage
        earlier = {"input"} | {o for s in STAGES[: STAGES.index(stage)] for o in s.outputs}
        assert set(stage.inputs) <= earlier, stage.name


def test_the_api_process_imports_no_heavy_module() -> None:
    """The API must start without cv2, pycolmap, moderngl or scipy's solvers: heavy imports stay
    inside the worker's stage modules (docs/architecture.md). A child process blocks them and
    builds the app, its routers and the OpenAPI schema."""
    import subprocess
    import sys

    code = """
import sys
BLOCKED = ("cv2", "pycolmap", "moderngl", "trimesh", "worker.pipeline.refine", "worker.pipeline.mesh")
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED or name in BLOCKED:
            raise ImportError(f"blocked heavy import: {name}")
        return None
sys.meta_path.insert(0, Block())
from backend.app import create_app
app = create_app()
app.openapi()
print(sorted(m for m in BLOCKED if m in sys.modules))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[]"


def test_a_worker_pool_process_imports_every_stage_module() -> None:
    """A Celery pool process imports every stage's module when it starts (``worker_process_init``,
    ``worker.tasks``), so that no job waits for them; a stage whose module does not import is
    logged, not raised (its stage fails with the error when it runs). A child process sends the
    signal with one stage's module made unimportable."""
    import subprocess
    import sys

    code = """
import logging, sys
from celery.signals import worker_process_init
import worker.tasks
from worker.pipeline.registry import STAGES
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "worker.pipeline.export":
            raise ImportError("blocked for the test")
        return None
sys.meta_path.insert(0, Block())
logging.basicConfig(level=logging.ERROR, stream=sys.stdout, format="LOGGED %(message)s")
before = sorted(s.target.split(":")[0] for s in STAGES if s.target.split(":")[0] in sys.modules)
worker_process_init.send(sender=None)
after = sorted(s.target.split(":")[0] for s in STAGES if s.target.split(":")[0] in sys.modules)
print("BEFORE", before)
print("AFTER", after)
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    modules = sorted(s.target.split(":")[0] for s in STAGES)
    assert "BEFORE []" in lines, done.stdout
    assert f"AFTER {sorted(m for m in modules if m != 'worker.pipeline.export')}" in lines, done.stdout
    assert any(
        line.startswith("LOGGED stage export: its module worker.pipeline.export:run does not import") for line in lines
    )
