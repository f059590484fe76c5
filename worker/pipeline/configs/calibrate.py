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
    ``merged_ftol``. Near the optimum the Huber IRLS steps gain ~1e-5 of the cost each for dozens of steps
    (templeRing: the last 28 of 40 steps gained 1e-4 of the cost in all); 1e-8 ran them all."""

    merged_ftol: float = Field(1e-5, gt=0, lt=1)
    """The first global adjustment after the merge (3 px Huber) stops when a step lowers the
    robust cost by less than this fraction of it (or after 100 steps); the outlier rejection and
    the 1 px rounds that follow finish the convergence. 1e-6 took templeRing 35 steps (0.95 CPU-s);
    1e-5 gives the same benchmark figures to three decimals except dinoSparseRing's centre error
    (1.449 → 1.466 %, a case without a centre bar)."""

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

    loop_shares_keyframe_features: bool = True
    """The loop closure matches the end key-frames' SIFT features of the key-frame matching (the
    ``keyframe_sift_features`` budget, one detection per frame) rather than its own 3000-keypoint
    detection: templeRing's matching 6.5 → 5.6 CPU-s (focal +0.26 → +0.44 %, centre 0.228 →
    0.231 %); dinoRing (fewer than 1500 keypoints a frame) and synthetic_stele (its loop links all
    rejected by the view angle) unchanged."""

    keyframe_sift_only: bool = True
    """For a video, adjust the key-frames and the intrinsics on the key-frame SIFT tracks alone
    (where every key-frame has enough of them), then register and adjust the other frames on the
    track stage's tracks with the key-frames held: tracked points drift by fractions of a pixel
    along a track (exposure changes, sliding), which bends a long sequence (synthetic_stele: key-frame
    rotation error 0.47° with all tracks, 0.04° with SIFT tracks only)."""

    orthographic_radius: float = Field(0.2, gt=0)
    """Views count as near-orthographic when half the image diagonal over the focal length is
    below this (dinoRing 0.12–0.13, templeRing 0.26, synthetic_stele above): there k1 and k2 are
    not estimated (a change of focal length mimics them) and the focal length comes from the long
    matched tracks (``orthographic_focal_min_views``)."""

    orthographic_focal_min_views: int = Field(4, ge=2, le=50)
    """On near-orthographic views, the focal length is re-estimated on the matched (SIFT) tracks
    seen in at least this many key-frames, then held (``calibrate.long_track_focal``). dinoRing:
    focal −5.54 → −0.76 %, centre 0.594 → 0.496 %; 3 views gave −3.83 %, 5 views −2.99 %. From the
    true cameras, the adjustment on tracks seen in ≥ 2, 3, 4 key-frames gave −5.4, −3.6, −0.6 %;
    the focal's standard deviation there is 1.3–2.3 %, so single figures move by ~2 % with small
    changes to the features (five other SIFT settings: −2.1, +1.8, −1.2, −1.1 % with this step, and
    −6.1 % where too few SIFT tracks left it off; without it such settings gave −6.1 … +11.4 %)."""

    keyframe_sift_min_observations: int = Field(40, ge=0)
    """Fewest SIFT observations in every key-frame for ``keyframe_sift_only`` to apply."""

    processes: int = Field(2, ge=1, le=64)
    """Processes for the calibration's independent Python-bound work: the focal-search trials and,
    with ``parallel_fragments``, the fragments after the first (``sfm/parallel.py``: forked, since a
    Celery prefork worker's daemonic children may not start ``multiprocessing`` children). Any
    number gives the same result; 1 runs everything in this process. templeRing on 2 cores: focal
    search 1.7 → 0.85 s, fragments 2.1 → 1.4 s."""

    parallel_fragments: bool = True
    """Calibrate the first fragment, then the others independently of each other (on
    ``processes`` processes), each starting from the first one's refined focal length; otherwise
    each fragment starts from the median focal length of those before it, one after the other.
    The benchmark's figures with it: templeRing and synthetic_stele the same, dinoRing's centre
    0.4960 → 0.4974 %, focal −0.759 → −0.763 %."""

    bundle_all_frames: bool = True
    """After registering the non-key frames, run one more bundle adjustment over every frame
    (otherwise the non-key frames get a motion-only adjustment only)."""

    min_registered_fraction: float = Field(0.5, gt=0, le=1)
    """Fail the stage when fewer than this fraction of the frames get a camera."""
