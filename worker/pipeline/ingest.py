"""The ``ingest`` stage: turn the job's source into a clean, numbered frame sequence.

Video: decode with OpenCV's FFmpeg backend, optionally de-interlace (field blend or field
discard with line interpolation), keep every ``stride``-th frame, drop exact duplicates, score
sharpness (variance of the Laplacian, Pech-Pacheco et al. 2000). Image set: read the images in
natural name order (the order ``input/manifest.json`` keeps).

Output ``frames/``: ``frame_00001.png`` ... named by the 1-based decoded frame number (for an
image set, its position), lossless PNG, and ``frames/index.json`` (see docs/workspace.md).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from worker.pipeline.configs import IngestConfig
from worker.pipeline.inputs import InputError
from worker.pipeline.registry import ProgressFn
from worker.pipeline.runner import StageError
from worker.pipeline.workspace import Workspace, read_json, write_json_atomic

PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]

WRITE_THREADS = 2
"""Frames encoded and written at once while the next ones decode."""

MAX_PENDING_WRITES = 8
"""Most decoded frames waiting to be written (bounds the memory held)."""


def deinterlace(frame: np.ndarray, mode: str) -> np.ndarray:
    """De-interlace an (H, W, 3) uint8 frame.

    ``blend``: each line becomes the mean of itself and the next line (the two fields blended);
    ``discard``: keep the even field and interpolate the odd lines from their neighbours.
    """
    if mode == "none":
        return frame
    f = frame.astype(np.float32)
    if mode == "blend":
        nxt = np.concatenate([f[1:], f[-1:]], axis=0)
        out = 0.5 * (f + nxt)
    elif mode == "discard":
        out = f.copy()
        below = np.concatenate([f[2::2], f[-2:-1]], axis=0) if f.shape[0] > 2 else f[0:1]
        odd = 0.5 * (f[0:-1:2] + below[: f[1::2].shape[0]])
        out[1::2] = odd[: out[1::2].shape[0]]
    else:
        raise ValueError(f"unknown de-interlace mode {mode!r}")
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of a (H, W) uint8 image: low means blurred."""
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def _video_frames(path: Path) -> tuple[dict[str, Any], Iterator[np.ndarray]]:
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise StageError("the video cannot be opened: unknown container or damaged file")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    from worker.pipeline.probe import fourcc_to_str

    info = {
        "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
        "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        "fps": fps if fps > 0 else None,
        "codec": fourcc_to_str(cap.get(cv2.CAP_PROP_FOURCC)),
        "frame_count": max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0),
    }

    def frames() -> Iterator[np.ndarray]:
        try:
            while True:
                ok, frame = cap.read()
                if not ok:
                    return
                yield frame
        finally:
            cap.release()

    return info, frames()


def _image_frames(ws: Workspace) -> tuple[dict[str, Any], list[str], Iterator[np.ndarray]]:
    manifest = read_json(ws.input_dir / "manifest.json")
    entries = manifest["images"]
    first = cv2.imread(str(ws.input_dir / entries[0]["file"]), cv2.IMREAD_COLOR)
    if first is None:
        raise StageError(f"image {entries[0]['name']!r} cannot be decoded")
    info = {
        "width": int(first.shape[1]),
        "height": int(first.shape[0]),
        "fps": None,
        "codec": None,
        "frame_count": len(entries),
    }

    def frames() -> Iterator[np.ndarray]:
        for entry in entries:
            img = cv2.imread(str(ws.input_dir / entry["file"]), cv2.IMREAD_COLOR)
            if img is None:
                raise StageError(f"image {entry['name']!r} cannot be decoded")
            if img.shape[:2] != first.shape[:2]:
                raise StageError(
                    f"image {entry['name']!r} is {img.shape[1]}×{img.shape[0]}, the first one "
                    f"{first.shape[1]}×{first.shape[0]}: all images of a set must have one size"
                )
            yield img

    return info, [str(e["name"]) for e in entries], frames()


def run(root: Path, out: Path, cfg: IngestConfig, progress: ProgressFn) -> dict[str, Any]:
    """Decode the source into ``out/frames`` and return the ingest report's figures."""
    ws = Workspace(root)
    video = ws.input_video()
    names: list[str] | None = None
    if video is not None:
        source = "video"
        info, frames = _video_frames(video)
    elif (ws.input_dir / "manifest.json").is_file():
        source = "images"
        info, names, frames = _image_frames(ws)
    else:
        raise StageError("the workspace has no input (input/video.* or input/images/)")
    if info["width"] * info["height"] > cfg.max_pixels:
        raise StageError(f"frames of {info['width']}×{info['height']} exceed the limit of {cfg.max_pixels} pixels")

    frames_dir = out / "frames"
    frames_dir.mkdir(parents=True)
    expected = max(info["frame_count"], 1)
    kept: list[dict[str, Any]] = []
    decoded = dropped_dup = 0
    previous: np.ndarray | None = None
    pending: deque[tuple[dict[str, Any], Future[float]]] = deque()

    def store(image: np.ndarray, file: str) -> float:
        """Write one frame (PNG encoding releases the GIL) and return its sharpness."""
        if not cv2.imwrite(str(frames_dir / file), image, PNG_PARAMS):
            raise StageError(f"could not write {file} (disk full?)")
        return round(sharpness(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)), 3)

    def settle(limit: int) -> None:
        while len(pending) > limit:
            entry, future = pending.popleft()
            entry["blur"] = future.result()

    pool = ThreadPoolExecutor(max_workers=WRITE_THREADS)
    try:
        for number, frame in enumerate(frames, start=1):
            decoded = number
            if (number - 1) % cfg.stride:
                continue
            if cfg.drop_duplicates and previous is not None and np.array_equal(frame, previous):
                dropped_dup += 1
                continue
            previous = frame
            image = deinterlace(frame, cfg.deinterlace) if source == "video" else frame
            file = f"frame_{number:05d}.png"
            fps = info["fps"]
            entry = {
                "index": len(kept),
                "file": file,
                "name": names[number - 1] if names else file,
                "frame_number": number,
                "time_s": round((number - 1) / fps, 6) if fps else None,
                "blur": None,
            }
            kept.append(entry)
            pending.append((entry, pool.submit(store, image, file)))
            settle(MAX_PENDING_WRITES)
            if len(kept) >= cfg.max_frames:
                break
            if number % 5 == 0:
                progress(min(number / expected, 0.99), f"decoded {number} frames")
        settle(0)
    except InputError as exc:
        raise StageError(str(exc)) from exc
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    if not kept:
        raise StageError("no frame could be decoded from the input")
    if len(kept) < 2:
        raise StageError("only one frame was kept; reconstruction needs at least 2")

    write_json_atomic(
        frames_dir / "index.json",
        {
            "source": source,
            "width": info["width"],
            "height": info["height"],
            "fps": info["fps"],
            "frames": kept,
        },
    )
    blur = np.array([f["blur"] for f in kept])
    truncated = source == "video" and info["frame_count"] > 0 and decoded < 0.9 * info["frame_count"] - 1
    return {
        "source": source,
        "probe": info,
        "decoded": decoded,
        "kept": len(kept),
        "dropped_duplicates": dropped_dup,
        "skipped_by_stride": decoded - len(kept) - dropped_dup if cfg.stride > 1 else 0,
        "truncated": bool(truncated),
        "blur": {
            "per_frame": blur.round(3).tolist(),
            "min": float(blur.min()),
            "median": float(np.median(blur)),
            "max": float(blur.max()),
        },
    }
