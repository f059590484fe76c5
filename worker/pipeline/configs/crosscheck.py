"""Options of the ``crosscheck`` stage (pycolmap as an independent referee of ``calibrate``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from worker.pipeline.configs.base import StageConfig


class CrosscheckConfig(StageConfig):
    """Options of the ``crosscheck`` stage."""

    enabled: bool = True
    """Run pycolmap on the key-frames and compare; ``false`` skips the comparison (the stage then
    only writes a report saying so)."""

    max_rotation_deg: float = Field(2.0, gt=0)
    """Warn when the median rotation difference between the two calibrations exceeds this."""

    max_centre_pct: float = Field(2.0, gt=0)
    """Warn when the median camera-centre difference exceeds this percentage of the scene size."""

    max_focal_pct: float | None = Field(10.0, gt=0)
    """Warn when pycolmap's focal length differs from ours by more than this percentage
    (``null``: focal lengths are reported, never judged). Loose by default: on near-orthographic
    views (long lenses) neither estimate pins the focal length down well."""

    gate: bool = False
    """Quality gate: fail the job (before the expensive stages) instead of only warning."""

    camera_model: Literal["SIMPLE_RADIAL", "RADIAL"] = "SIMPLE_RADIAL"
    """pycolmap's camera model: one camera shared by all key-frames, principal point fixed at the
    image centre, focal length and radial distortion refined (``SIMPLE_RADIAL``: k1 only)."""

    retry_without_distortion: bool = True
    """When the first reconstruction leaves key-frames unregistered, map again with the
    distortion held at zero and keep the model that registers more key-frames (helps
    near-orthographic views, where k1 and the focal length trade off)."""

    max_images: int = Field(16, ge=2, le=500)
    """Most key-frames given to pycolmap; more are thinned evenly (pycolmap's time grows with
    the number of matched pairs: on the 240-frame stele, 16 key-frames take ~25 s here, 20 take
    39 s, all 43 over 10 min)."""

    max_features: int = Field(2048, ge=256, le=65_536)
    """Most SIFT features pycolmap extracts per key-frame (COLMAP's default is 8192). Matching
    time grows with the square: on the stele's 16 key-frames (about 4.7 k found), exhaustive
    matching took 14 s with 8192, 12 s with 4096 and 5 s with 2048. pycolmap agreed with ours as
    well at 2048: rotation 0.067° against 0.064° with 4096."""

    fallback_step: int = Field(0, ge=0)
    """Without a key-frame list in ``reports/calibrate.json``, take every n-th frame (``0``:
    the smallest step that gives at most ``max_images`` frames)."""

    exhaustive_max_images: int = Field(30, ge=2)
    """Match every pair of key-frames up to this many; above it, match each key-frame with its
    ``overlap`` successors, wrapping round from the last key-frame to the first to close a ring
    (in place of COLMAP's vocabulary-tree loop detection, which needs a downloaded tree)."""

    overlap: int = Field(10, ge=1)
    """Successors each key-frame is matched with when the set is too large for exhaustive
    matching."""

    min_common_frames: int = Field(4, ge=3)
    """Fewest key-frames registered by both calibrations for the comparison to be made."""

    seed: int = 0
    """Random seed of pycolmap's RANSAC and mapper (results may still vary with thread timing)."""
