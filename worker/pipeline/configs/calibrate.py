"""Options of the ``calibrate`` stage (divide-and-conquer self-calibration, Sainz et al. 2003 §2.1)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from worker.pipeline.configs.base import StageConfig


class CalibrateConfig(StageConfig):
    """Options of the ``calibrate`` stage."""

    distortion: Literal["auto", "none", "k1", "k1k2"] = "auto"
    """Radial distortion to estimate: ``auto`` adds k1 (then k2) only where the data determines
    them (bounded, dropped on near-orthographic views); ``none`` keeps a pinhole camera."""

    refine_principal_point: bool | Literal["auto"] = "auto"
    """Refine the principal point (cx, cy) from the global adjustment of the key-frames on:
    ``false`` holds it at the image centre, ``true`` frees it, ``auto`` frees it only where the
    data determines it and moves it away from the centre (``sfm/selfcal.py``: its standard deviation
    from the normal equations at most 0.5 % of the image diagonal, the offset within 10 % of the
    diagonal, the centre rejected by a χ² test at 0.1 %)."""

    max_fragment_keyframes: int = Field(12, ge=3, le=200)
    """Most key-frames in one fragment before the sequence is split."""

    register_all_frames: bool = True
    """Register every non-key frame by resection against the final points."""

    fragment_overlap: int = Field(3, ge=1, le=50)
    """Key-frames shared by consecutive fragments (the merge aligns fragments on them and their points)."""

    keyframe_min_shared_ratio: float = Field(0.6, gt=0, lt=1)
    """A new key-frame is taken before the tracks shared with the previous one drop below this
    fraction of the previous key-frame's tracks."""

    keyframe_min_disparity: float = Field(0.015, ge=0, lt=1)
    """Smallest median track displacement for a parallax key-frame, as a fraction of the image diagonal."""

    keyframe_max_gap: int = Field(30, ge=1, le=10_000)
    """Most frames between two key-frames."""

    focal_px: float | None = Field(None, gt=0)
    """Known focal length (px) to start from instead of searching for it (it is still refined)."""

    ransac_threshold_px: float = Field(2.0, gt=0)
    """Inlier threshold of the essential-matrix and PnP RANSAC (px)."""

    max_reprojection_error_px: float = Field(3.0, gt=0)
    """Observations reprojecting farther than this after an adjustment are rejected as outliers (px)."""

    final_max_reprojection_error_px: float = Field(2.0, gt=0)
    """Outlier threshold of the last rounds of the global adjustment (px)."""

    global_ftol: float = Field(1e-5, gt=0, lt=1)
    """The global adjustments after their first (3 px Huber) round, the distortion trials and
    every round of the adjustment over all frames stop when a step lowers the robust cost by less
    than this fraction of it (or after their step limit); the first round after the merge stops at
    1e-6. Near the optimum the Huber IRLS steps gain ~1e-5 of the cost each for dozens of steps
    (templeRing: the last 28 of 40 steps gained 1e-4 of the cost in all); 1e-8 ran them all."""

    min_triangulation_angle_deg: float = Field(1.0, ge=0, lt=90)
    """Smallest triangulation angle of a new 3D point (degrees)."""

    loop_closure: bool = True
    """Match the first key-frames against the last ones (orbits come back to their start) and add
    the verified matches as observations before the global adjustment."""

    rematch_image_sets: bool = True
    """For an image set, match every pair of images with SIFT and add the tracks (the track stage
    matches neighbours only, so a photo set taken out of order does not chain)."""

    keyframe_sift_window: int = Field(5, ge=0, le=100)
    """For a video, also match SIFT features of each key-frame with those of the next this many
    key-frames and add the tracks (0: off). Tracked points slide over wide baselines; SIFT
    tracks between key-frames are denser and do not drift."""

    keyframe_sift_features: int = Field(1500, ge=100, le=20_000)
    """Strongest SIFT keypoints kept per key-frame for that matching (its cost grows with the square).
    1500 rather than 2000: templeRing's centre error 0.34 → 0.23 %, synthetic_stele's rotation
    0.052 → 0.047° (its centre 0.058 → 0.077 %, still within the 0.1 % bar)."""

    keyframe_sift_only: bool = True
    """For a video, adjust the key-frames and the intrinsics on the key-frame SIFT tracks alone
    (where every key-frame has enough of them), then register and adjust the other frames on the
    track stage's tracks with the key-frames held: tracked points drift by fractions of a pixel
    along a track (exposure changes, sliding), which bends a long sequence (synthetic_stele: key-frame
    rotation error 0.47° with all tracks, 0.04° with SIFT tracks only)."""

    keyframe_sift_min_observations: int = Field(40, ge=0)
    """Fewest SIFT observations in every key-frame for ``keyframe_sift_only`` to apply."""

    bundle_all_frames: bool = True
    """After registering the non-key frames, run one more bundle adjustment over every frame
    (otherwise the non-key frames get a motion-only adjustment only)."""

    min_registered_fraction: float = Field(0.5, gt=0, le=1)
    """Fail the stage when fewer than this fraction of the frames get a camera."""
