"""The ordered stage registry: one entry per stage, the single source for the CLI subcommands,
the Celery task chain, the progress bar and the API's list of stages.

Stage functions are referenced by import path and loaded on first use, so reading the registry
never imports cv2 or any other heavy module.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from worker.pipeline.configs import (
    CalibrateConfig,
    CarveConfig,
    ColourConfig,
    CrosscheckConfig,
    ExportConfig,
    ExposureConfig,
    IngestConfig,
    MeshConfig,
    StageConfig,
    TrackConfig,
)

ProgressFn = Callable[[float, str], None]
"""Called by a stage with its own progress in [0, 1] and a short message."""

StageFn = Callable[[Path, Path, Any, ProgressFn], dict[str, Any]]
"""``fn(workspace_root, staging_dir, config, progress) -> report metrics``: reads its inputs from
the workspace, writes its outputs under the staging dir (same relative paths), returns the
figures that go into ``reports/<stage>.json``."""


@dataclass(frozen=True)
class Stage:
    """One pipeline stage."""

    name: str
    """Short name, used in CLI commands, API options and report file names."""
    target: str
    """``module:function`` of the stage function (a :data:`StageFn`)."""
    config: type[StageConfig]
    """The stage's frozen config model."""
    weight: float
    """Share of the whole job's progress bar."""
    inputs: tuple[str, ...]
    """Workspace paths the stage reads."""
    outputs: tuple[str, ...]
    """Workspace paths the stage writes (renamed into place on success)."""
    summary: str
    """One line for ``apadana stages`` and the docs."""

    def load(self) -> StageFn:
        module_name, func_name = self.target.split(":")
        fn: StageFn = getattr(importlib.import_module(module_name), func_name)
        return fn


STAGES: tuple[Stage, ...] = (
    Stage(
        name="ingest",
        target="worker.pipeline.ingest:run",
        config=IngestConfig,
        weight=0.3,
        inputs=("input",),
        outputs=("frames",),
        summary="probe and decode the video (or read the images), de-interlace, subsample, score blur",
    ),
    Stage(
        name="track",
        target="worker.pipeline.track:run",
        config=TrackConfig,
        weight=0.7,
        inputs=("frames",),
        outputs=("tracks",),
        summary="KLT feature tracks (Shi–Tomasi + pyramidal Lucas–Kanade, checked), or SIFT matches",
    ),
    Stage(
        name="calibrate",
        target="worker.pipeline.calibrate:run",
        config=CalibrateConfig,
        weight=1.5,
        inputs=("frames", "tracks", "input"),
        outputs=("calibration",),
        summary="divide-and-conquer self-calibration: key-frames, fragments, merge, global bundle adjustment",
    ),
    Stage(
        name="crosscheck",
        target="worker.pipeline.crosscheck:run",
        config=CrosscheckConfig,
        weight=1.0,
        inputs=("frames", "calibration"),
        outputs=("crosscheck",),
        summary="pycolmap's own reconstruction of the key-frames, aligned to ours and compared",
    ),
    Stage(
        name="exposure",
        target="worker.pipeline.exposure:run",
        config=ExposureConfig,
        weight=0.3,
        inputs=("frames", "tracks"),
        outputs=("exposure",),
        summary="per-frame colour gains from the colours of tracked points (robust sparse least squares)",
    ),
    Stage(
        name="carve",
        target="worker.pipeline.carve:run",
        config=CarveConfig,
        weight=2.0,
        inputs=("frames", "calibration", "exposure"),
        outputs=("carve",),
        summary="voxel carving by plane sweeps with a colour-consistency test on the GPU (moderngl, EGL)",
    ),
    Stage(
        name="mesh",
        target="worker.pipeline.mesh:run",
        config=MeshConfig,
        weight=1.5,
        inputs=("carve", "frames", "calibration"),
        outputs=("surface",),
        summary="stereo free-space carving, SurfaceNets (Gibson 1998) over the volume (opened), relaxed, refined by NCC",
    ),
    Stage(
        name="colour",
        target="worker.pipeline.colour:run",
        config=ColourConfig,
        weight=0.5,
        inputs=("frames", "calibration", "exposure", "surface"),
        outputs=("colour",),
        summary="per-vertex colour: visibility-tested, angle- and distance-weighted, exposure-corrected",
    ),
    Stage(
        name="export",
        target="worker.pipeline.export:run",
        config=ExportConfig,
        weight=0.3,
        inputs=("surface", "colour", "calibration"),
        outputs=("mesh", "viewer"),
        summary="PLY and GLB with vertex colours, Draco GLB for the web, camera path and points for the viewer",
    ),
)

STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)


def get_stage(name: str) -> Stage:
    """The stage called ``name``; ``KeyError`` with the valid names otherwise."""
    for stage in STAGES:
        if stage.name == name:
            return stage
    raise KeyError(f"unknown stage {name!r}; stages are: {', '.join(STAGE_NAMES)}")


def stage_slice(start: str | None = None, until: str | None = None) -> tuple[Stage, ...]:
    """The stages from ``start`` to ``until`` inclusive, in pipeline order."""
    i = STAGE_NAMES.index(get_stage(start).name) if start else 0
    j = STAGE_NAMES.index(get_stage(until).name) if until else len(STAGES) - 1
    if j < i:
        raise ValueError(f"--until {until!r} comes before --from {start!r}")
    return STAGES[i : j + 1]


def overall_progress(done: tuple[str, ...] | list[str], current: str | None, fraction: float) -> float:
    """Whole-job progress in [0, 1] from the finished stages and the current stage's fraction."""
    total = sum(s.weight for s in STAGES)
    value = sum(s.weight for s in STAGES if s.name in done)
    if current is not None and current not in done:
        value += get_stage(current).weight * min(max(fraction, 0.0), 1.0)
    return min(value / total, 1.0)
