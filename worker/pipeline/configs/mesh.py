"""Options of the ``mesh`` stage (constrained elastic SurfaceNets, Gibson 1998; Sainz et al. 2003 §2.3)."""

from __future__ import annotations

from pydantic import Field

from worker.pipeline.configs.base import StageConfig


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

    min_component_fraction: float = Field(0.05, ge=0, le=1)
    """Drop solid components (6-connected voxels) smaller than this fraction of the largest one
    before meshing (carving leaves floating specks, and lids of air at the top of the box where
    the views see the far, uniform ground: 1.4 % of the stele's volume); 0 keeps every component."""

    max_faces: int | None = Field(None, ge=4)
    """Face budget: when the SurfaceNet has more triangles, the volume is resampled to the
    coarser grid that gives at most this many and meshed again, which keeps the mesh a closed
    manifold (``null``: the full-resolution SurfaceNet)."""

    open_at_ground: bool = True
    """When the carving box stands on the ground (``carve/volume.npz`` has ``floor_on_ground``),
    leave the mesh open there: the faces on the box's floor are the cut through the object's foot,
    not a surface of it. ``false``: keep them (a closed mesh, e.g. for 3D printing)."""
