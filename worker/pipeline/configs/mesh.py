"""Options of the ``mesh`` stage (constrained elastic SurfaceNets, Gibson 1998; Sainz et al. 2003 §2.3)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from worker.pipeline.configs.base import StageConfig

AUTO_OPENING = 2
"""The opening radius (voxels) ``auto`` takes for a volume carved by the colour test alone."""


class RefineConfig(StageConfig):
    """Photo-consistent refinement of the mesh (:mod:`worker.pipeline.refine`): each vertex moves
    along its normal to the depth where its views' patches correlate best."""

    enabled: Literal["auto", "on", "off"] = "auto"
    """``on``: refine when the workspace has cameras (``calibration/``) and frames; ``auto``: the
    same, except when the carve started from a silhouette pre-carve (a dark background: turntable
    sets, whose object turns under a fixed light, so its shading is not the same surface colour
    from view to view, and whose outline the hull already fixes; on the Middlebury ring videos
    with our cameras refining lowered the mesh's silhouette IoU 0.969 → 0.952 (temple) and
    0.961 → 0.947 (dino)); ``off``: the mesh stays where SurfaceNets put it."""

    views: int = Field(24, ge=2, le=256)
    """Registered frames compared, evenly spread over the sequence."""

    views_per_vertex: int = Field(5, ge=2, le=16)
    """Each vertex compares its this many most frontal views (the most frontal is the reference)."""

    min_cos: float = Field(0.3, ge=0.0, lt=1.0)
    """A view counts for a vertex only when ``cos θ ≥ min_cos`` (θ between the normal and the
    direction to the camera): grazing views stretch the patch and correlate poorly."""

    inward: float = Field(6.0, ge=0.0, le=20.0)
    """Deepest offset searched into the solid, in voxels (carving errs outward mostly, but not
    only: see ``outward``)."""

    outward: float = Field(6.0, ge=0.0, le=20.0)
    """Farthest offset searched out of the solid, in voxels. A range deeper than it is wide
    biases the vertices whose scores are flat (a random peak) inward, and carving also takes
    true surface away in places (pits in synthetic_stele's plinth top, 3–6 voxels deep):
    synthetic_stele, true cameras, F-score at 2 % 89.1 % with 1 outward / 5 inward, 90.1 % with
    4 / 6 (session 4); with the opening and spacing 1.0, 92.2 % with 4 / 6, 92.3 % with 5 / 6,
    92.7 % with 6 / 6, 92.6 % with 8 / 6, 92.8 % with 7 / 7 (but accuracy p90 1.97 % against
    1.93 % with 6 / 6); deeper inward alone (9 or 12 with 4 out) falls on false peaks: 90.5 /
    88.7 %."""

    step: float = Field(1.0, gt=0.0, le=4.0)
    """Offset step, in voxels (the peak is refined between steps by a parabola). synthetic_stele
    (range 6 / 6, spacing 1.0): F-score at 2 % 92.72 % with 0.75 (17 offsets), 92.73 % with 1.0
    (13 offsets: the time of the 14 that 4 / 6 at 0.75 took)."""

    patch: int = Field(5, ge=3, le=11)
    """Patch side, in samples (centred on the point; an even side puts no sample at it)."""

    spacing: float = Field(0.8, gt=0.0, le=4.0)
    """Distance between patch samples on the tangent plane, in voxels. synthetic_stele, true
    cameras (range 4 / 6, step 0.75): F-score at 2 % 91.6 % with 0.6, 92.2 % with 1.0, 92.1 % with
    1.3 (``patch`` 7 at 0.6: 92.1 %, for twice the time); with range 6 / 6, step 1: 92.3 / 92.6 /
    92.7 % with 0.6 / 0.8 / 1.0: a wider patch correlates its fine stone texture more surely. The
    tests' textured sphere seen by 8 ring views (45° apart) moves less with 1.0 (median 1.4 of its
    2.5 voxels, 1.6 with 0.8, 1.8 with 0.6), hence 0.8."""

    silhouette_margin: float = Field(3.0, ge=0.0, le=20.0)
    """A view's patch counts only this many voxels or more inside the mesh's outline in that
    view (its silhouette, and its inner occluding edges): the carved mesh is fatter than the
    object, and a patch across the object's edge correlates between views on the edge against
    what lies behind, not on the surface."""

    depth_jump: float = Field(12.0, gt=0.0, le=100.0)
    """Neighbouring pixels of a view's depth map whose depths differ by more than this many
    voxels make an inner occluding edge (one part of the mesh in front of another). The carved
    surface's own voxel steps jump by up to ~12 voxels at grazing angles (synthetic_stele: 99th
    percentile 12.6): F-score at 2 % 86.9 % with 4, 89.9 % with 10, 90.1 % with 12, 90.3 % with
    16 (the tests' smooth two-sphere scene moves a little more with larger values)."""

    min_contrast: float = Field(0.15, ge=0.0, le=2.0)
    """A vertex's score curve must peak at least this much above its median to count at all
    (its confidence grows over the next 0.25). Smooth colour gradients correlate at every offset:
    the tests' smooth spheres peak a median 0.045 above (90th percentile 0.15), synthetic_stele's
    stone 0.34 (10th percentile 0.11)."""

    cell: float = Field(1.0, ge=0.0, le=8.0)
    """Scores are computed for one vertex per cube of this many voxels (the rest follow through
    the smoothing); 0 scores every vertex (up to ``max_scored``). synthetic_stele: F-score at 2 %
    90.1 % with 1 (95 k vertices scored, refinement 13 s), 89.4 % with 2 (27 k, 5 s)."""

    max_scored: int = Field(120_000, ge=1000)
    """At most about this many vertices are scored: a finer mesh gets coarser cells (the time
    goes with the number scored: synthetic_stele at 200 voxels scores 95 k in ~10 s here)."""

    smoothing: float = Field(1.0, ge=0.0, le=1000.0)
    """λ of the screened-Laplacian regularisation of the offsets (larger: smoother)."""

    iterations: int = Field(1, ge=1, le=10)
    """Search-and-move passes (visibility is recomputed between them). A second pass moves the
    vertices that the first put right on by another voxel, inward (synthetic_stele: F-score at 2 %
    90.1 % after one pass, 87.9 % after two)."""

    depth_faces: int = Field(30_000, ge=0)
    """Visibility depth maps are rendered from a vertex-clustered proxy of about this many faces
    (as in the colour stage; 0: the full mesh)."""

    backend: Literal["auto", "gl", "numpy"] = "auto"
    """Where the visibility depth maps are rendered: ``gl`` (OpenGL 4.3, headless EGL),
    ``numpy`` (the reference rasteriser, the same maps) or ``auto`` (GL, NumPy when no GL 4.3
    context can be created)."""


class FreeSpaceConfig(StageConfig):
    """Free-space carving from plane-sweep depth maps before meshing
    (:mod:`worker.pipeline.freespace`): small-baseline stereo in the frames cuts away the air
    that the colour test kept in front of the surface it sees."""

    enabled: Literal["auto", "on", "off"] = "auto"
    """``on``: carve when the workspace has cameras (``calibration/``) and frames; ``auto``: the
    same, except for a volume carved from silhouettes (a turntable set on a dark background,
    where the hull already fixes the outline and a fixed light shades the turning object
    differently from view to view); ``off``: mesh the carved volume as it is."""

    views: int = Field(32, ge=1, le=1024)
    """Reference frames, spread evenly over the sequence (each gets a depth map). synthetic_stele,
    true cameras, ``nearer`` 3 and no fill: accuracy p90 1.26 % of the diagonal with 24, 1.09 %
    with 48 (1.52 % without free-space carving); with the defaults 0.69 / 0.62 / 0.61 % with 24 /
    32 / 48 (freespace 12 / 16 / 26 s)."""

    partner_angles: tuple[float, ...] = Field((12.0,), min_length=1, max_length=4)
    """Angles (degrees, seen from the centroid of the solid voxels tested) between a reference frame and its partner
    frames: two partners per angle, one each side where the path allows. Small angles match
    reliably but measure depth coarsely (on synthetic_stele partners 3 and 6 frames away, about
    3° and 6°, left 80 % of the pixels unconfident; 8° and 16° confident on 60 %); with 48
    references, (8°, 16°) and (12°) give the same accuracy (p90 0.61 %), the second in 26 s
    instead of 39."""

    nearer: float = Field(14.0, ge=0.0, le=32.0)
    """Depths searched in front of the carved surface, in voxels: the colour test carves stone
    too, and ``fill`` can only bring back what the search reaches. synthetic_stele, true cameras
    (p90 of the accuracy, % of the diagonal; ``fill`` = ``nearer`` − 2): 1.07 % with 6 and no
    fill, 0.85 / 0.77 / 0.69 / 0.61 % with 6 / 8 / 10 / 14 (freespace 28 / 31 / 30 / 39 s)."""

    deeper: float = Field(24.0, gt=0.0, le=64.0)
    """Depths searched behind the carved surface, in voxels (along the ray: at grazing angles a
    few voxels along the normal are many along the ray). synthetic_stele, true cameras: p90
    1.38 / 0.59 / 0.48 / 0.48 % with 10 / 16 / 24 / 32 (freespace 17 / 17 / 18 / 18 s)."""

    step: float = Field(1.0, gt=0.0, le=4.0)
    """Depth step, in voxels. synthetic_stele (``nearer`` 3, no fill): p90 1.09 % with 1, 1.14 %
    with 2 (half the time)."""

    window: int = Field(7, ge=3, le=21)
    """Side of the NCC window, in pixels."""

    min_score: float = Field(0.6, ge=-1.0, le=1.0)
    """A pixel's best depth counts when its mean NCC reaches this (synthetic_stele, ``nearer`` 3,
    no fill: p90 1.09 % with 0.6, 1.10 % with 0.7)."""

    uniqueness: float = Field(0.05, ge=0.0, le=2.0)
    """… and beats every depth more than two steps away by this much (a flat or double-peaked
    curve says nothing)."""

    margin: float = Field(2.0, gt=0.0, le=16.0)
    """A voxel votes empty in a reference when it lies more than this many voxels in front of the
    measured depth, surface when within it."""

    votes: int = Field(2, ge=1, le=64)
    """A voxel is carved when at least this many references vote it empty, and more vote empty
    than surface (synthetic_stele, ``nearer`` 3, no fill: p90 1.09 % with 2, 1.15 % with 3)."""

    fill: float = Field(12.0, ge=0.0, le=32.0)
    """Reach of the filling, in voxels (0: off): an empty voxel within this many voxels (+
    ``margin``) of the carved solid is made solid when at least ``fill_votes`` references see it behind their
    measured surface (by more than half a voxel, by at most ``fill`` + ``margin`` voxels) and not
    behind the carved one, and more of them so than see it in front of their measured surface (the
    colour test also carves stone, where its views disagree: on synthetic_stele with true cameras
    4.6 voxels deep in the median, 7.8 at the 90th percentile)."""

    fill_votes: int = Field(3, ge=1, le=64)
    """References that must see an empty voxel behind their surface for it to be filled
    (synthetic_stele, ``nearer`` 8, ``fill`` 6: p90 0.77 % with 3, 0.74 % with 2)."""

    backend: Literal["auto", "gl", "numpy"] = "auto"
    """Where the prior depth maps are rendered: ``gl`` (OpenGL 4.3, headless EGL), ``numpy`` (the
    reference rasteriser) or ``auto`` (GL, NumPy when no GL 4.3 context can be created)."""


class MeshConfig(StageConfig):
    """Options of the ``mesh`` stage (binary volume → smooth triangle mesh)."""

    iterations: int = Field(10, ge=0, le=1000)
    """Relaxation iterations of the surface net: each moves every node toward the mean of its
    linked neighbours and clamps it back into its surface cube (0: nodes stay at the cube centres,
    i.e. the blocky voxel surface)."""

    relaxation: float = Field(0.5, gt=0, le=1)
    """Step of each relaxation iteration, as a fraction of the way from a node to the mean of its
    neighbours (1: all the way; smaller values are slower but never oscillate)."""

    shrink_free: bool = True
    """Follow each relaxation step by Taubin's negative step (λ|μ smoothing, 1995), which cancels
    the shrinking of plain Laplacian relaxation (about 0.2 voxel inward on a sphere after 20
    plain steps); ``false``: Gibson's plain relaxation."""

    opening: Literal["auto"] | Annotated[int, Field(strict=True, ge=0, le=8)] = "auto"
    """Radius (voxels) of a morphological opening of the volume before meshing, which removes solid
    parts narrower than ``2 · opening + 1`` voxels: the lumps of air that colour carving keeps where
    a few textureless or grazing views happen to agree; it also rounds convex edges by about
    ``opening`` voxels (:func:`worker.pipeline.mesh.open_volume`).
    ``auto``: 2 for a volume carved by the colour test alone, 0 for one carved from silhouettes
    (the hull fixes its outline; thin true parts such as the temple's columns would go). On
    synthetic_stele with true cameras (carve output, refined) 0 / 1 / 2 / 3 voxels gave F-score at
    2 % 90.1 / 91.5 / 91.5 / 91.2 %, accuracy p90 2.45 / 2.18 / 2.09 / 2.03 % of the diagonal,
    completeness 95.5 / 94.8 / 93.9 / 92.6 % and colour error 17.9 / 16.4 / 15.4 / 14.9 levels."""

    min_component_fraction: float = Field(0.05, ge=0, le=1)
    """Drop solid components (6-connected voxels) smaller than this fraction of the largest one
    before meshing (carving leaves floating specks, and lids of air at the top of the box where
    the views see the far, uniform ground: 1.4 % of the stele's volume); 0 keeps every component."""

    def opening_radius(self, silhouette_carved: bool) -> int:
        """The opening's radius for a volume carved from silhouettes or not (``auto`` resolved)."""
        if self.opening == "auto":
            return 0 if silhouette_carved else AUTO_OPENING
        return self.opening

    max_faces: int | None = Field(None, ge=4)
    """Face budget: when the SurfaceNet has more triangles, the volume is resampled to the
    coarser grid that gives at most this many and meshed again, which keeps the mesh a closed
    manifold (``null``: the full-resolution SurfaceNet)."""

    open_at_ground: bool = True
    """When the carving box stands on the ground (``carve/volume.npz`` has ``floor_on_ground``),
    leave the mesh open there: the faces on the box's floor are the cut through the object's foot,
    not a surface of it. ``false``: keep them (a closed mesh, e.g. for 3D printing)."""

    freespace: FreeSpaceConfig = FreeSpaceConfig()
    """Free-space carving from stereo depth maps before meshing (needs cameras and frames)."""

    refine: RefineConfig = RefineConfig()
    """Photo-consistent refinement of the mesh after meshing (needs cameras and frames)."""
