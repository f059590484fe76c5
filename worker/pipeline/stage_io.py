"""Readers of the workspace files that several stages take as input, each failing with a
:class:`~worker.pipeline.runner.StageError` that says which stage to run first."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from worker.pipeline.colmap_io import Model, read_model
from worker.pipeline.runner import StageError
from worker.pipeline.workspace import read_json


def read_frames(root: Path) -> dict[str, Any]:
    """``frames/index.json`` of the workspace ``root`` (the ingest stage's frame list)."""
    path = root / "frames" / "index.json"
    if not path.is_file():
        raise StageError(f"no frames: {path} is missing (run the ingest stage first)")
    index: dict[str, Any] = read_json(path)
    return index


def read_calibration(root: Path) -> Model:
    """The COLMAP model in ``calibration/`` (text, or binary through pycolmap)."""
    folder = root / "calibration"
    if not (folder / "images.txt").is_file() and not (folder / "images.bin").is_file():
        raise StageError(f"no calibration: {folder} holds no model (calibrate or import cameras first)")
    try:
        return read_model(folder)
    except (OSError, ValueError) as exc:
        raise StageError(f"cannot read the calibration in {folder}: {exc}") from exc
