"""Options of the ``carve`` stage: hardware-accelerated voxel carving with a colour-consistency
test (Sainz, Bagherzadeh & Susin, SIACG 2002; Sainz et al., EG 2003 §2.2), after space carving
(Kutulakos & Seitz, IJCV 2000) and voxel colouring (Seitz & Dyer, IJCV 1999)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from worker.pipeline.configs.base import StageConfig

Vec3 = tuple[float, float, float]


class CarveConfig(StageConfig):
    """Options of the ``carve`` stage."""

    # ---- the volume ----------------------------------------------------------------------
    resolution: int = Field(200, ge=8, le=1024)
    """Voxels along the longest axis of the box; the other axes get the same (cubic) voxel size."""

    box_min: Vec3 | None = None
    """World-coordinate lower corner of the carving box; with ``box_max``, overrides the box
    estimated from the sparse points."""

    box_max: Vec3 | None = None
    """World-coordinate upper corner of the carving box (give both corners or neither)."""

    box_percentile: float = Field(2.0, ge=0.0, lt=50.0)
    """Box from the sparse points: per axis, the ``p``-th and ``(100 - p)``-th percentiles of the
    point coordinates (robust to stray points) …"""

    box_margin: float = Field(0.15, ge=0.0, le=2.0)
    """… each side then grown by this fraction of the box's extent along that axis."""

    box_object_fraction: float | None = Field(0.5, gt=0.0)
    """Box from the sparse points near the object only: those within this fraction of the median
    camera distance of the point where the optical axes converge (the ground and background around
    an object carry points too). ``null``: all points."""

    ground: Literal["auto", "off"] = "auto"
    """``auto``: when the sparse points show a ground plane under the object (RANSAC among planes
    near-perpendicular to the camera path's up direction), the box from the points stands on it —
    z along the ground's normal, x along the object's longest horizontal extent, the floor
    ``ground_clearance`` voxels above the ground — so the mesh ends at the ground and comes out
    upright; ``off``: a box along the world axes over the points. Ignored with ``box_min``/``box_max``."""

    ground_clearance: float = Field(2.0, ge=0.0, le=50.0)
    """Height of the box's floor above the ground plane, in voxels: the colour test cannot carve the
    voxels resting on a textured ground, which every view sees alike through them."""

    ground_box_percentile: float = Field(5.0, ge=0.0, lt=50.0)
    """``box_percentile`` across (along the ground) for a box standing on the ground: the points
    above the ground near the object include stones, tufts and mistriangulated ground points
    (synthetic_stele with its true cameras: 2 gives a box of 1.83 × 1.11 m around the 1.0 × 0.54 m
    stele, 5 gives 1.54 × 0.75 m). Upwards ``box_percentile`` holds (an object's top carries few
    points)."""

    ground_tolerance: float = Field(0.005, gt=0.0, le=0.2)
    """A sparse point lies on the ground when within this fraction of the median camera distance
    (to the point the cameras look at) of the plane."""

    # ---- the views -----------------------------------------------------------------------
    views: int = Field(24, ge=2, le=32)
    """Frames used for the colour-consistency test, chosen for even coverage of the camera path
    (equal arc length along a video's path; farthest-point sampling of an image set)."""

    # ---- the colour-consistency test -----------------------------------------------------
    histogram_bins: int = Field(8, ge=2, le=32)
    """Bins per colour channel of a footprint histogram (soft, linear binning); the three
    channel histograms are concatenated."""

    correlation_threshold: float = Field(0.4, ge=-1.0, le=1.0)
    """Two views *agree* when their footprint histograms' Pearson correlation (OpenCV's
    ``HISTCMP_CORREL``) is at least this …"""

    colour_threshold: float | None = Field(None, ge=0.0, le=255.0)
    """… and their footprints' mean colours (exposure-corrected, 0–255 levels) differ by at most
    this much in every channel: the colour-variance test of voxel colouring (Seitz & Dyer 1999),
    which tells apart natural textures whose coarse histograms correlate (255: histograms only).
    ``None`` (auto): ``colour_threshold_hull`` after a silhouette pre-carve, else from the
    images (``colour_threshold_min``, ``colour_contrast_factor``)."""

    colour_threshold_hull: float = Field(255.0, ge=0.0, le=255.0)
    """The automatic threshold with a silhouette pre-carve; 255: off, the histograms alone refine
    the hull. Turntable sets (the Middlebury rings) turn the object under a fixed light, so its
    shading, and mean colour, differ between views (dinoSparseRing at 64³: mean IoU 0.937 with
    255, 0.936 with 40, 0.04 with 12)."""

    colour_threshold_min: float = Field(12.0, ge=0.0, le=255.0)
    """The automatic threshold without one is at least this: what a still (Lambertian) surface
    point filmed by a moving camera varies by between views from noise, compression, vignetting
    and the exposure gains' error (synthetic_stele: 8 carves the stele away, 12 keeps 90 % of it
    within 2 % of the box diagonal at 200 voxels) …"""

    colour_contrast_factor: float = Field(0.33, gt=0.0, le=4.0)
    """… and at least this times the images' colour change over one projected voxel
    (:func:`worker.pipeline.carving.threshold.offset_contrast`, its 90th percentile), the error
    that the voxel's offset from the surface brings on strongly textured objects (fine natural
    textures measure 27–39 levels, the tests' painted sphere 154)."""

    colour_threshold_knee: float = Field(0.0, ge=0.0, le=255.0)
    """Below this brightness (0–255: the largest channel of the brighter of the two footprints'
    mean colours) the mean-colour threshold falls linearly from ``colour_threshold`` to
    ``colour_threshold_floor`` at 0, the same in every channel: texture contrast, in bytes, scales
    with the light a surface gets, so a threshold that tells sunlit views apart is loose in a cast
    shadow (synthetic_stele: the shadowed faces' footprints at about half the sunlit ones' levels,
    BGR medians 61–69 / 80–86 / 93–97 against 121 / 167 / 198; the largest channel, so that a
    channel dark by the stone's hue keeps its light's threshold). 0: off, the same threshold at
    every level; no effect with the threshold at 255 (histograms only). Off by default: on
    synthetic_stele (true cameras, threshold 12) it carves the shadowed air (air bulges on the
    −x faces 21 → 8–10 % of their samples) but eats as much stone (eaten −x 5 → 12–15 %, lit −y
    8 → 21 %): accuracy p90 1.515 % off, 1.60–1.62 % with knee 150–160, floor 4–6."""

    colour_threshold_floor: float = Field(6.0, ge=0.0, le=255.0)
    """The brightness-scaled threshold at brightness 0 (0–255 levels): what the mean colours of
    a dark footprint of a few pixels vary by from sensor noise (σ ≈ 2 levels a pixel) and
    compression alone (synthetic_stele: true-surface footprint pairs differ by 4–5 levels at
    their 80th percentile below 40 levels, 10–12 above 100). At or above ``colour_threshold``:
    off."""

    saturation_level: int = Field(254, ge=1, le=256)
    """A footprint pixel's channel is *clipped* when its byte is at least this (or the exposure
    gain took it to 1): the footprint's mean in that channel is then only a lower bound of what the
    scene would give, and the mean-colour test asks only that the other view be no more than
    ``colour_threshold`` *darker* there (the interval ``[mean, ∞)`` of a censored value; HDR
    radiometry leaves saturated pixels out for this reason, Debevec & Malik, SIGGRAPH 1997). The
    camera clips before the exposure gains are undone, so a clipped pixel's corrected value
    follows the gain, not the scene: on synthetic_stele's sunlit plinth top (red 252 raw on
    average) the corrected red ranged over 0.96–1.08 × its median between the views, and the
    carve ate up to 16 voxels into the stone. 254 allows for a level of sensor noise on a clipped pixel. F-score at 2 % there with
    255 / 254 / 253: 95.7 / 95.8 / 96.2 %, 92.6 % off; 250 keeps a slab of air before the sky
    at the box's top. 256: off."""

    partner_fraction: float = Field(0.5, ge=0.0, le=1.0)
    """A visible view is *consistent* when it agrees with at least this fraction of the other
    visible views (rounded up) …"""

    min_consistent_fraction: float = Field(0.5, gt=0.0, le=1.0)
    """… and a surface voxel is kept when at least this fraction of its visible views is
    consistent; it is carved otherwise."""

    free_fraction: float = Field(0.6, ge=0.0, le=1.0)
    """Without a silhouette pre-carve, ``partner_fraction`` and ``min_consistent_fraction`` are
    raised to at least this: the colour test alone must then carve the air in front of a natural
    background, where views close together agree on any voxel (synthetic_stele at 200 voxels, 24
    views, colour threshold 12: F-score at 2 % 54 % with 0.5, 84 % with 0.6). With few views
    (a voxel seen by about 5) 0.6 asks 3 of 4 partners and may carve the object: set 0.5 there."""

    min_views: int = Field(2, ge=2, le=32)
    """A voxel seen (unoccluded) by fewer views than this cannot be judged and is kept."""

    min_footprint_pixels: int = Field(1, ge=1, le=64)
    """Fewest unoccluded footprint pixels for a view to count as seeing the voxel."""

    footprint_scale: float = Field(1.0, gt=0.0, le=4.0)
    """Footprint of a voxel in a view: the square of side ``footprint_scale × s f / z`` pixels
    around its projected centre (``s`` voxel size, ``z`` depth); sampled on at most 8 × 8 pixels."""

    depth_tolerance: float = Field(1.75, ge=0.0, le=10.0)
    """Depth (shadow) map test: a footprint pixel sees the voxel when the map's depth is no more
    than this many voxel sizes in front of the voxel's centre."""

    splat_scale: float = Field(1.75, ge=1.0, le=4.0)
    """Depth maps are rendered by splatting each surface voxel as a square of side
    ``splat_scale × s f / z`` pixels (≥ √3 ≈ 1.73 covers the projected cube: no holes)."""

    # ---- the sweep -----------------------------------------------------------------------
    sweep_axis: Literal["auto", "x", "y", "z"] = "auto"
    """Axis of the progressive plane sweep; ``auto``: the box axis most nearly parallel to the
    viewing directions (fewest grazing views)."""

    alternate: bool = True
    """Reverse the sweep direction on every pass (the depth maps of one pass then serve as the
    starting maps of the next, so no extra render is needed)."""

    max_sweeps: int = Field(80, ge=1, le=10_000)
    """Stop after this many sweeps even if voxels were still carved in the last one."""

    min_carved_fraction: float = Field(0.001, ge=0.0, lt=1.0)
    """Also stop once a round of sweeps (the last two, one per direction, with ``alternate``)
    carved fewer than this fraction of the solid voxels in each sweep (0: the paper's rule,
    sweep until a sweep carves nothing). The last sweeps of a long carve each take a few voxels
    off the surface for the time of a full sweep (synthetic_stele, true cameras: 52 sweeps to a
    standstill, 44 with 0.001, the same F-score at 2 %: 80.5 / 80.6 %, in session 3). Both
    directions, because one can carve little while the other still carves much (the stele with
    passes over the slices: 453 against 2,208 voxels)."""

    slice_passes: int = Field(1, ge=1, le=100_000)
    """Passes over each slice in a sweep: after the first, the voxels that the pass's carving
    newly exposed in the slice (solid in-slice neighbours of carved voxels, not tested in this
    sweep yet) are tested at once, until a pass exposes none or this many passes were made. 1 (the default): the paper's sweep, where they
    wait for the next sweep, so that carving moves along the slices by one voxel per sweep.
    Measured in session 10 (1 against 1000 passes): dinoRing's speed case without the pre-carve
    33 → 15 sweeps, 45.8 → 26.8 s; synthetic_stele with true cameras 39 → 33 sweeps and no
    faster, the mesh's p90 error 0.48 → 0.57 % and F-score at 2 % 99.75 → 98.94 % (exposed
    voxels are judged at once with the start-of-sweep maps, so from the swept side only)."""

    skip_unchanged: bool = True
    """Run the colour test on a surface voxel only when what the views see of it changed since
    its last test (a 64-bit signature of the seen footprint pixels; 8 bytes per voxel); the
    others keep their verdict, kept. The same volume as testing them all (but for a signature
    collision when several views change, odds of about 2⁻⁶⁴ per voxel visited); off: every
    surface voxel in every sweep, as the paper does."""

    # ---- the optional visual-hull pre-carve ----------------------------------------------
    silhouette: Literal["auto", "on", "off"] = "auto"
    """Silhouette pre-carve (visual hull, Laurentini 1994) before the colour sweeps: ``auto``
    when the frames have a dark (black) background, ``on`` always, ``off`` never."""

    silhouette_threshold: float = Field(0.19, gt=0.0, lt=1.0)
    """Object pixels are brighter than this (largest colour channel, 0–1); the Middlebury
    recipe's value."""

    silhouette_close_px: int = Field(7, ge=0, le=50)
    """Morphological closing radius (pixels) that bridges dark shadows on the object before
    filling holes."""

    silhouette_dilate_px: int = Field(1, ge=0, le=50)
    """Dilation of each object mask (pixels) for the threshold's and the calibration's errors …"""

    silhouette_voxel_margin: float = Field(0.0, ge=0.0, le=2.0)
    """… plus this many times the voxel's largest projected radius: 1 keeps every voxel whose
    circumscribed sphere reaches the mask (a conservative hull: no voxel of the object is lost to
    the voxel grid); 0 tests the voxel centres against the masks as they are (closer to the true
    silhouette, but voxels the object only partly fills may go)."""

    silhouette_frames: int = Field(64, ge=2, le=1000)
    """Most frames used for the pre-carve (all posed frames up to this many, evenly chosen)."""

    # ---- execution -----------------------------------------------------------------------
    backend: Literal["gl", "numpy"] = "gl"
    """``gl``: OpenGL 4.3 compute shaders through moderngl (EGL, headless; Mesa llvmpipe or a
    GPU driver); ``numpy``: the reference kernels (slow; for debugging and small grids)."""

    @model_validator(mode="after")
    def _check_box(self) -> CarveConfig:
        if (self.box_min is None) != (self.box_max is None):
            raise ValueError("give both box_min and box_max, or neither")
        if (
            self.box_min is not None
            and self.box_max is not None
            and any(hi <= lo for lo, hi in zip(self.box_min, self.box_max, strict=True))
        ):
            raise ValueError(f"box_max {self.box_max} must exceed box_min {self.box_min} on every axis")
        if self.min_views > self.views:
            raise ValueError(f"min_views ({self.min_views}) exceeds views ({self.views})")
        return self
