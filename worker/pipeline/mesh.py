"""The ``mesh`` stage: binary occupancy volume → smooth triangle mesh by constrained
elastic SurfaceNets (S. Gibson, "Constrained Elastic SurfaceNets: Generating Smooth Surfaces
from Binary Segmented Data", MICCAI 1998), as in Sainz et al. 2003 §2.3.

Method (all steps vectorised over the whole grid; no Python loop over voxels):

1. Clean-up: a morphological opening of radius ``opening`` removes the solid parts too narrow
   for it (colour carving's lumps of air; :func:`open_volume`), then solid components
   (6-connected) smaller than ``min_component_fraction`` of the largest are dropped (before
   and after the free-space carving of :mod:`worker.pipeline.freespace`); the volume is then made *well-composed* (Latecki, "3D well-composed
   pictures", 1997) by filling the fewest voxels that remove the critical configurations — two
   solid voxels (or two empty ones) that touch only along an edge or at a corner. A well-composed
   solid has a 2-manifold boundary, so the net below is a closed manifold.
2. Nodes: one per *surface cube*, the cube spanned by 2×2×2 neighbouring voxel centres whose
   corners are neither all solid nor all empty, placed first at the cube's centre.
3. Links and faces: every pair of face-adjacent voxels with different occupancy is crossed by
   one quad whose four corners are the nodes of the four cubes around that voxel edge; its order
   is counter-clockwise seen from the empty side (outward). The quad edges are the net's links.
4. Relaxation (Gibson's energy minimisation): each iteration moves every node a fraction
   ``relaxation`` of the way to the mean of its linked neighbours (a Jacobi step on the sum of
   squared link lengths) and clamps it back into its own surface cube, so the surface stays
   within the original segmentation.
5. Triangles: each quad is split along its shorter diagonal (orientation kept); area-weighted
   vertex normals. Optional face budget ``max_faces``: the volume is resampled to a coarser grid
   and meshed again (:func:`coarsened_net`), which keeps the mesh a closed manifold. (The vertex
   clustering with quadric-optimal representatives here, Lindstrom, "Out-of-core simplification
   of large polygonal models", SIGGRAPH 2000, serves the colour stage's depth proxy and the
   export's coarse level; it keeps the shape, not always the manifold property.)
6. Open floor: when the carving box stood on the ground (``floor_on_ground`` in the volume) and
   ``open_at_ground`` is on (the default), the faces closing the net on the box's floor are
   dropped (:func:`open_floor`): the mesh is then open there, a manifold with one boundary loop
   per cut, and ``topology`` reports it (``closed_manifold`` false).

Input: ``carve/volume.npz`` (``occupancy`` (X, Y, Z) uint8, ``world_from_voxel`` (4, 4) float64
mapping a voxel index (its centre) to world, ``voxel_size``; optional ``floor_on_ground``,
``silhouette_carved``).
Output: ``surface/surface.npz``:

| array | shape, type | meaning |
|---|---|---|
| ``vertices`` | (V, 3) float64 | world coordinates (the calibration's frame) |
| ``faces`` | (F, 3) int32 | vertex indices, counter-clockwise seen from outside |
| ``normals`` | (V, 3) float32 | unit outward vertex normals |
| ``voxel_size`` | () float64 | edge of a voxel in world units (scale of the mesh's detail) |
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, sparse

from worker.pipeline.configs.mesh import MeshConfig
from worker.pipeline.registry import ProgressFn
from worker.pipeline.runner import StageError

VOLUME_FILE = Path("carve") / "volume.npz"
SURFACE_FILE = Path("surface") / "surface.npz"

_QUAD_CORNERS = ((0, 0), (1, 0), (1, 1), (0, 1))
"""Offsets (along the two other axes b, c, with (a, b, c) cyclic) of the four cubes around a
voxel edge along axis a, in counter-clockwise order seen from +a (since e_b × e_c = e_a)."""


@dataclass(frozen=True)
class SurfaceNet:
    """A relaxed surface net in voxel index coordinates (voxel (i, j, k) centred at (i, j, k))."""

    vertices: NDArray[np.float64]
    """(V, 3) node positions."""
    faces: NDArray[np.int32]
    """(F, 3) triangles, counter-clockwise seen from the empty side."""
    cube_min: NDArray[np.float64]
    """(V, 3) lower corner of each node's cube (the node stays in ``[cube_min, cube_min + 1]``)."""
    moved: float
    """Largest node displacement (voxels) in the last relaxation iteration."""
    added_voxels: int
    """Voxels filled to make the volume well-composed."""


# --------------------------------------------------------------------------------------------
# volume clean-up


def open_volume(occ: NDArray[np.bool_], radius: int) -> tuple[NDArray[np.bool_], int | None]:
    """Morphological opening (Serra, "Image analysis and mathematical morphology", 1982): erosion
    then dilation by the 6-connected octahedron of ``radius`` voxels: the union of the octahedra
    that fit inside the solid. Removes the parts in which it does not fit (narrower than
    ``2 · radius + 1`` voxels) and rounds convex edges and corners to its shape (at radius 2 a
    right-angled edge loses the 3 voxels of its cross-section nearest the edge); never adds a
    voxel, and opening twice changes nothing. Beyond the grid the volume
    continues as at its border (edge padding), so a solid cut by the box — an object's foot on
    the box floor — is not eaten from the cut. Returns the opened (X, Y, Z) bool volume and the
    number of voxels removed — or the volume unchanged and None when the opening would leave
    nothing (all of it thinner than the octahedron: better the lumps than no mesh)."""
    if radius <= 0 or not occ.any():
        return occ, 0
    padded = np.pad(occ, radius, mode="edge")
    cross = ndimage.generate_binary_structure(3, 1)
    opened = ndimage.binary_opening(padded, cross, iterations=radius)
    inner = tuple(slice(radius, -radius) for _ in range(3))
    out = np.asarray(opened[inner], dtype=bool)
    if not out.any():
        return occ, None
    return out, int(occ.sum() - out.sum())


def drop_small_components(occ: NDArray[np.bool_], fraction: float) -> tuple[NDArray[np.bool_], int, int]:
    """Remove 6-connected solid components smaller than ``fraction`` × the largest one.

    Returns the cleaned (X, Y, Z) bool volume, the number of components dropped and of voxels
    dropped."""
    if fraction <= 0 or not occ.any():
        return occ, 0, 0
    labels, n = ndimage.label(occ)
    if n <= 1:
        return occ, 0, 0
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    keep = sizes >= fraction * sizes.max()
    keep[0] = False
    out = keep[labels]
    dropped = int(np.sum(~keep[1:]))
    return out, dropped, int(occ.sum() - out.sum())


def _mixed_cubes(o: NDArray[np.bool_]) -> NDArray[np.intp]:
    """Flat indices (into the (X-1, Y-1, Z-1) grid of cubes) of the cubes of the (X, Y, Z) bool
    volume ``o`` whose eight corners are neither all solid nor all empty (separable AND / OR)."""
    lo, hi = o, o
    for axis in range(3):
        a = tuple(slice(0, -1) if i == axis else slice(None) for i in range(3))
        b = tuple(slice(1, None) if i == axis else slice(None) for i in range(3))
        lo, hi = lo[a] & lo[b], hi[a] | hi[b]
    return np.flatnonzero((hi & ~lo).ravel())


_CORNERS = tuple((i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1))
"""The eight corners of a cube; corner ``c`` and ``7 - c`` are opposite."""

_FACES = tuple(
    (square[0], square[1], square[3], square[2])
    for axis in range(3)
    for side in (0, 1)
    for square in [[c for c in range(8) if _CORNERS[c][axis] == side]]
)
"""The six 2×2 faces of a cube as corner indices (v00, v01, v11, v10): v00–v11 and v01–v10 are
the diagonals."""


def _cube_corners(o: NDArray[np.bool_], cubes: NDArray[np.intp]) -> tuple[NDArray[np.bool_], NDArray[np.intp]]:
    """(N, 8) corner values of the given cubes of ``o`` and the (N, 8) flat voxel indices."""
    sy, sz = o.shape[1], o.shape[2]
    c0, c1, c2 = np.unravel_index(cubes, (o.shape[0] - 1, sy - 1, sz - 1))
    base = (c0 * sy + c1) * sz + c2
    offsets = np.array([(i * sy + j) * sz + k for i, j, k in _CORNERS])
    voxels = base[:, None] + offsets[None, :]
    return o.ravel()[voxels], voxels


def make_well_composed(o: NDArray[np.bool_], max_rounds: int = 50) -> tuple[NDArray[np.intp], int]:
    """Fill voxels of ``o`` **in place** until no critical configuration is left (Latecki, "3D
    well-composed pictures", 1997), so that the boundary of the solid is a 2-manifold.

    ``o``: (X, Y, Z) bool with an empty border layer. Critical: in a 2×2 square of any axis
    plane, two solid voxels on one diagonal and two empty ones on the other; in a 2×2×2 cube,
    exactly two solid voxels at opposite corners, or exactly two empty ones. Such configurations
    only occur in mixed cubes, so only those are examined; each round fills one voxel of every
    critical configuration (filling only adds, so it terminates). Returns the flat indices of
    the mixed cubes of the repaired volume and the number of voxels added."""
    added = 0
    flat = o.reshape(-1)
    for _ in range(max_rounds):
        cubes = _mixed_cubes(o)
        v, idx = _cube_corners(o, cubes)
        fill = []
        for a, b, c, d in _FACES:  # diagonals a–c and b–d
            first = v[:, a] & v[:, c] & ~v[:, b] & ~v[:, d]
            second = v[:, b] & v[:, d] & ~v[:, a] & ~v[:, c]
            fill += [idx[first, b], idx[second, a]]
        count = v.sum(axis=1)
        for k in range(4):
            two_solid = (count == 2) & v[:, k] & v[:, 7 - k]
            two_empty = (count == 6) & ~v[:, k] & ~v[:, 7 - k]
            fill += [idx[two_solid, k ^ 4], idx[two_empty, k]]  # k ^ 4: the corner next to k along x
        todo = np.unique(np.concatenate(fill))
        if len(todo) == 0:
            return cubes, added
        flat[todo] = True
        added += len(todo)
    raise StageError(f"the volume could not be made well-composed in {max_rounds} rounds ({added} voxels added)")


# --------------------------------------------------------------------------------------------
# the surface net


def relax(
    vertices: NDArray[np.float64],
    neighbours: NDArray[np.int32],
    lower: NDArray[np.float64],
    iterations: int,
    relaxation: float,
    shrink_free: bool = True,
) -> tuple[NDArray[np.float64], float]:
    """Constrained relaxation of a net (Gibson 1998): each step moves every node a fraction
    ``relaxation`` of the way to the mean of its linked neighbours, then clamps it into its box
    ``[lower, lower + 1]``. With ``shrink_free`` each iteration adds Taubin's negative step
    (μ = −(λ + 0.03), "A signal processing approach to fair surface design", SIGGRAPH 1995),
    which cancels the shrinking of plain Laplacian relaxation.

    ``neighbours``: (V, K) linked node of each node, ``-1`` for none. Returns the positions and
    the largest displacement in the last iteration."""
    n = len(vertices)
    linked = neighbours >= 0
    deg = linked.sum(axis=1)
    indptr = np.concatenate([[0], np.cumsum(deg)])
    weights = np.repeat(1.0 / np.maximum(deg, 1), deg).astype(np.float32)
    mean = sparse.csr_matrix((weights, neighbours[linked], indptr), shape=(n, n))  # mean of the neighbours
    lo = lower.astype(np.float32)
    hi = lo + np.float32(1.0)
    steps = (relaxation, -(relaxation + 0.03)) if shrink_free else (relaxation,)
    v = vertices.astype(np.float32)
    moved = 0.0
    for _ in range(iterations):
        start = v.copy()
        for step in steps:
            target = mean @ v
            target -= v
            target *= np.float32(step)
            v += target
            np.clip(v, lo, hi, out=v)
        start -= v
        moved = float(np.abs(start).max())
        if moved < 1e-4:
            break
    return v.astype(np.float64), moved


def net_links(
    o: NDArray[np.bool_], cubes: NDArray[np.intp], corners: NDArray[np.bool_], vid: NDArray[np.int32]
) -> NDArray[np.int32]:
    """(V, 6) linked neighbour of each node (``-1``: none) in the directions −x, +x, −y, +y, −z,
    +z: the node of the face-adjacent cube, linked when the 2×2 square of voxels the two cubes
    share is mixed (then the link is an edge of the net's quads). ``corners``: the (V, 8) corner
    values of the ``cubes`` (:func:`_cube_corners`)."""
    cshape = tuple(n - 1 for n in o.shape)
    strides = (cshape[1] * cshape[2], cshape[2], 1)
    out = np.full((len(cubes), 6), -1, dtype=np.int32)
    for a, bit in enumerate((4, 2, 1)):
        for side in (0, 1):
            square = corners[:, [c for c in range(8) if bool(c & bit) == bool(side)]]
            mixed = square.any(axis=1) & ~square.all(axis=1)
            out[mixed, 2 * a + side] = vid[cubes[mixed] + (strides[a] if side else -strides[a])]
    return out


def surface_net(
    occ: NDArray[np.bool_],
    iterations: int = 10,
    relaxation: float = 0.5,
    shrink_free: bool = True,
    repair: bool = True,
) -> SurfaceNet:
    """Constrained elastic SurfaceNet (Gibson 1998) of a binary (X, Y, Z) volume.

    The volume is padded with one empty layer, so the net is closed even where the solid touches
    the grid's border; with ``repair`` it is first made well-composed (:func:`make_well_composed`),
    which makes the net a closed 2-manifold. Vertices are in voxel index coordinates of ``occ``."""
    occ = np.asarray(occ, dtype=bool)
    start = np.array([np.flatnonzero(np.any(occ, axis=tuple(k for k in range(3) if k != a)))[0] for a in range(3)])
    stop = np.array([np.flatnonzero(np.any(occ, axis=tuple(k for k in range(3) if k != a)))[-1] + 1 for a in range(3)])
    o = np.pad(occ[tuple(slice(int(i), int(j)) for i, j in zip(start, stop, strict=True))], 1)  # crop to the solid
    solid = int(o.sum())
    cube_flat = make_well_composed(o)[0] if repair else _mixed_cubes(o)
    added = int(o.sum()) - solid
    cshape = tuple(n - 1 for n in o.shape)
    vid = np.full(int(np.prod(cshape)), -1, dtype=np.int32)
    vid[cube_flat] = np.arange(len(cube_flat), dtype=np.int32)
    # Cube c spans padded voxels c..c+1 = voxels c-1..c of ``occ``: its lower corner is c - 1.
    cube_min = np.stack(np.unravel_index(cube_flat, cshape), axis=1).astype(np.float64) - 1.0 + start
    strides = (cshape[1] * cshape[2], cshape[2], 1)
    corners, _ = _cube_corners(o, cube_flat)
    quads = []
    for a, bit in enumerate((4, 2, 1)):
        # The voxel edge from a cube's lower corner p to p + e_a (corner 0 to corner ``bit``)
        # is crossed by the surface when the two differ; each such edge is seen from exactly one
        # cube. Its quad joins the four cubes around it: lower corners p - e_b·{0,1} - e_c·{0,1}.
        b, c = (a + 1) % 3, (a + 2) % 3
        cross = corners[:, 0] != corners[:, bit]
        outward = corners[cross, 0]  # solid at p, empty at p + e_a: the normal is +e_a
        base = cube_flat[cross] - strides[b] - strides[c]
        quad = np.stack([vid[base + db * strides[b] + dc * strides[c]] for db, dc in _QUAD_CORNERS], axis=1)
        quad[~outward] = quad[~outward][:, ::-1]
        quads.append(quad)
    q = np.concatenate(quads)
    v = cube_min + 0.5
    moved = 0.0
    if iterations > 0:
        links = net_links(o, cube_flat, corners, vid)
        v, moved = relax(v, links, cube_min, iterations, relaxation, shrink_free)
    return SurfaceNet(vertices=v, faces=triangulate(q, v), cube_min=cube_min, moved=moved, added_voxels=added)


def open_floor(net: SurfaceNet) -> tuple[SurfaceNet, int]:
    """``net`` without the faces that close it on the grid's floor (z index 0): those whose three
    nodes lie in the cubes between the empty padding layer under the grid and its first layer.
    When the carving box stands on the ground these are the cut through the object's foot, no
    surface of it (a stele or a column base has no visible underside). Returns the net without
    the nodes only the cap used, and the number of faces dropped."""
    under = net.cube_min[:, 2] <= -1.0
    cap = np.all(under[net.faces], axis=1)
    faces = net.faces[~cap]
    used = np.zeros(len(net.vertices), bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1  # nodes of the cap alone go, so that every vertex is on a face
    return (
        replace(net, vertices=net.vertices[used], cube_min=net.cube_min[used], faces=remap[faces].astype(np.int32)),
        int(cap.sum()),
    )


def triangulate(quads: NDArray[np.int32], vertices: NDArray[np.float64]) -> NDArray[np.int32]:
    """(2Q, 3) int32 triangles of (Q, 4) quads, each split along its shorter diagonal; the
    corner order (orientation) is kept."""
    if len(quads) == 0:
        return np.zeros((0, 3), np.int32)
    p = vertices[quads]
    d02 = np.sum((p[:, 0] - p[:, 2]) ** 2, axis=1)
    d13 = np.sum((p[:, 1] - p[:, 3]) ** 2, axis=1)
    use02 = d02 <= d13
    a, b, c, d = quads.T
    t = np.empty((len(quads), 2, 3), dtype=np.int32)
    t[:, 0, 0], t[:, 0, 1], t[:, 0, 2] = a, b, np.where(use02, c, d)  # (a, b, c) or (a, b, d)
    t[:, 1, 0], t[:, 1, 1], t[:, 1, 2] = np.where(use02, a, b), c, d  # (a, c, d) or (b, c, d)
    return t.reshape(-1, 3)


# --------------------------------------------------------------------------------------------
# mesh helpers


def vertex_normals(vertices: NDArray[np.float64], faces: NDArray[np.integer]) -> NDArray[np.float64]:
    """(V, 3) unit area-weighted vertex normals (the sum of the incident faces' cross products);
    a vertex with no face gets (0, 0, 0)."""
    p = vertices[faces]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    index = faces.T.ravel()  # vertex of each (corner, face), corner-major
    n = np.stack([np.bincount(index, weights=np.tile(fn[:, k], 3), minlength=len(vertices)) for k in range(3)], axis=1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def face_edges(faces: NDArray[np.integer]) -> NDArray[np.int64]:
    """(3 F, 2) int64 directed edges of the (F, 3) triangles, in face order: all first edges
    (v0 → v1), then all second (v1 → v2), then all third (v2 → v0)."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)


def topology(faces: NDArray[np.integer], n_vertices: int) -> dict[str, Any]:
    """Edge counts of a triangle mesh: ``edges``, ``boundary_edges`` (used by one face),
    ``nonmanifold_edges`` (by more than two), ``misoriented_edges`` (an interior edge whose two
    faces run it the same way), ``euler`` (V − E + F over the used vertices), ``closed_manifold``."""
    e = face_edges(faces)
    key = np.minimum(e[:, 0], e[:, 1]) * n_vertices + np.maximum(e[:, 0], e[:, 1])
    forward = e[:, 0] < e[:, 1]
    uniq, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    fwd = np.bincount(inv, weights=forward, minlength=len(uniq))
    used = len(np.unique(faces))
    boundary = int(np.sum(cnt == 1))
    nonmanifold = int(np.sum(cnt > 2))
    misoriented = int(np.sum((cnt == 2) & (fwd != 1)))
    return {
        "edges": len(uniq),
        "boundary_edges": boundary,
        "nonmanifold_edges": nonmanifold,
        "misoriented_edges": misoriented,
        "euler": used - len(uniq) + len(faces),
        "closed_manifold": boundary == 0 and nonmanifold == 0 and misoriented == 0,
    }


def coarsened_net(
    occ: NDArray[np.bool_], max_faces: int, faces_now: int, cfg: MeshConfig, max_tries: int = 6
) -> tuple[SurfaceNet, NDArray[np.float64]]:
    """The surface net of ``occ`` resampled to a coarser grid, so that it has at most
    ``max_faces`` faces: a SurfaceNet's face count goes as the inverse square of the voxel size,
    so the grid is scaled by ``s = √(faces_now / max_faces)`` (trilinear resampling of the
    occupancy, solid above ½), then by a little more while the budget is exceeded. Unlike
    decimating the mesh, this keeps the net a closed manifold. Returns the net (vertices in
    coarse voxel indices) and the (3,) scale per axis from a coarse index to an index of ``occ``
    (``ndimage.zoom``'s corner-aligned mapping)."""
    factor = float(np.sqrt(faces_now / max_faces))
    for _ in range(max_tries):
        shape = np.maximum(np.round(np.array(occ.shape) / factor).astype(int), 2)
        coarse = ndimage.zoom(occ.astype(np.float32), shape / np.array(occ.shape), order=1, grid_mode=False) > 0.5
        if coarse.any():
            net = surface_net(coarse, cfg.iterations, cfg.relaxation, cfg.shrink_free)
            if len(net.faces) <= max_faces:
                scale = (np.array(occ.shape) - 1) / np.maximum(np.array(coarse.shape) - 1, 1)
                return net, scale.astype(np.float64)
            factor *= float(np.sqrt(len(net.faces) / max_faces)) * 1.01
        else:
            factor /= 1.2
    raise StageError(f"could not meet the face budget of {max_faces} in {max_tries} resamplings")


def _cluster_quadrics(
    vertices: NDArray[np.float64], faces: NDArray[np.integer], label: NDArray[np.int64], n: int
) -> NDArray[np.float64]:
    """(n, 4, 4) sum over each cluster's vertices of the area-weighted plane quadrics (Garland &
    Heckbert 1997) of their faces: one sparse (cluster × face) incidence product."""
    p = vertices[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area = np.linalg.norm(normal, axis=1)
    normal /= np.maximum(area, 1e-300)[:, None]
    plane = np.concatenate([normal, -np.sum(normal * p[:, 0], axis=1, keepdims=True)], axis=1)
    pairs = [(r, c) for r in range(4) for c in range(r, 4)]
    per_face = 0.5 * area[:, None] * np.stack([plane[:, r] * plane[:, c] for r, c in pairs], axis=1)
    nf = len(faces)
    incidence = sparse.csr_matrix((np.ones(3 * nf), (label[faces].ravel(), np.repeat(np.arange(nf), 3))), shape=(n, nf))
    sums = incidence @ per_face  # (n, 10); a face counted once per corner in the cluster
    q = np.zeros((n, 4, 4))
    for k, (r, c) in enumerate(pairs):
        q[:, r, c] = q[:, c, r] = sums[:, k]
    return q


def _cluster(
    vertices: NDArray[np.float64], faces: NDArray[np.integer], size: float
) -> tuple[NDArray[np.int64], NDArray[np.int32]]:
    """Cluster label (V,) of each vertex on a grid of cells of edge ``size`` and the (F', 3)
    faces between clusters (degenerate and duplicate faces dropped, orientation kept)."""
    cell = np.floor((vertices - vertices.min(axis=0)) / size).astype(np.int64)
    dims = cell.max(axis=0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    _u, label = np.unique(key, return_inverse=True)
    f = label[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    s = np.sort(f, axis=1)
    n = int(label.max()) + 1 if len(label) else 1
    if n < 2**21:  # a sorted triple as one int64 key: 1-D unique is far faster than rows
        _s, first = np.unique((s[:, 0] * n + s[:, 1]) * n + s[:, 2], return_index=True)
    else:
        _s, first = np.unique(s, axis=0, return_index=True)
    return label.astype(np.int64), f[np.sort(first)].astype(np.int32)


def cluster_mesh(
    vertices: NDArray[np.float64], faces: NDArray[np.integer], size: float
) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.int32]]:
    """Vertex clustering on a uniform grid of cells of edge ``size`` (Rossignac & Borrel 1993),
    one representative per cell at the minimum of the cell's summed quadrics, clamped to the
    box of the cell's vertices (Lindstrom 2000). Returns the vertices and faces of the result
    and, for each input vertex, its representative (``-1`` where its cluster lost every face)."""
    label, f = _cluster(vertices, faces, size)
    rep, remap, f2 = _representatives(vertices, faces, label, f)
    return rep, f2, remap[label]


def cluster_decimate(
    vertices: NDArray[np.float64], faces: NDArray[np.int32], max_faces: int
) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.int32]]:
    """:func:`cluster_mesh` with the cell size found by bisection so that at most ``max_faces``
    triangles remain (and, where the bisection allows, more than 97 % of them). Returns the
    vertices, the faces and each input vertex's representative (``-1``: none), as
    :func:`cluster_mesh`."""
    # Cells of edge ~ e·√(F / max_faces) (e: median edge) leave about max_faces faces; bisect
    # on a log scale around that guess.
    edge = float(np.median(np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 1]], axis=1))) or 1.0
    guess = edge * np.sqrt(len(faces) / max(max_faces, 1))
    small, large = np.log(guess / 8), np.log(guess * 8)
    best: tuple[NDArray[np.int64], NDArray[np.int32]] | None = None
    for _ in range(16):
        size = float(np.exp(0.5 * (small + large)))
        label, f = _cluster(vertices, faces, size)
        if len(f) <= max_faces:
            best, large = (label, f), np.log(size)
            if len(f) > 0.97 * max_faces:
                break
        else:
            small = np.log(size)
    label, f = best or _cluster(vertices, faces, float(np.exp(large)))
    rep, remap, f2 = _representatives(vertices, faces, label, f)
    return rep, f2, remap[label]


def _representatives(
    vertices: NDArray[np.float64], faces: NDArray[np.integer], label: NDArray[np.int64], f: NDArray[np.int32]
) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.int32]]:
    """The quadric-optimal representative of each used cluster (see :func:`cluster_mesh`), the
    renumbering of the clusters (``-1``: unused) and the faces ``f`` renumbered."""
    n = int(label.max()) + 1
    q4 = _cluster_quadrics(vertices, faces, label, n)
    counts = np.bincount(label, minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(label, weights=vertices[:, k], minlength=n) for k in range(3)], axis=1)
    mean = sums.astype(np.float64) / counts[:, None]
    a, b = q4[:, :3, :3], -q4[:, :3, 3]
    # Regularised minimum: (A + εI) x = b + ε mean keeps flat cells at their mean.
    eps = 1e-3 * np.trace(a, axis1=1, axis2=2)[:, None, None] / 3.0 + 1e-18
    rep = np.linalg.solve(a + eps * np.eye(3), (b + eps[:, :, 0] * mean)[:, :, None])[:, :, 0]
    order = np.argsort(label, kind="stable")
    starts = np.searchsorted(label[order], np.arange(n))
    box_lo = np.minimum.reduceat(vertices[order], starts, axis=0)
    box_hi = np.maximum.reduceat(vertices[order], starts, axis=0)
    rep = np.clip(rep, box_lo, box_hi)  # keep each representative inside its cluster's box
    used = np.unique(f)
    remap = np.full(n, -1, np.int32)
    remap[used] = np.arange(len(used), dtype=np.int32)
    return rep[used], remap, remap[f]


# --------------------------------------------------------------------------------------------
# the stage


@dataclass(frozen=True)
class Volume:
    """``carve/volume.npz`` as the mesh stage reads it."""

    occupancy: NDArray[np.bool_]
    """(X, Y, Z) solid voxels."""
    world_from_voxel: NDArray[np.float64]
    """(4, 4) voxel index (its centre) → world."""
    voxel_size: float
    on_ground: bool
    """The box's floor stands on the ground (``floor_on_ground``)."""
    silhouette_carved: bool
    """The silhouette pre-carve (visual hull) shaped it (``silhouette_carved``)."""


def _load_volume(root: Path) -> Volume:
    path = root / VOLUME_FILE
    if not path.is_file():
        raise StageError(f"no carved volume at {VOLUME_FILE} (run the carve stage first)")
    with np.load(path) as z:
        missing = {"occupancy", "world_from_voxel"} - set(z.files)
        if missing:
            raise StageError(f"{VOLUME_FILE} lacks {', '.join(sorted(missing))}")
        occ = np.asarray(z["occupancy"]).astype(bool)
        world = np.asarray(z["world_from_voxel"], dtype=np.float64)
        voxel = float(z["voxel_size"]) if "voxel_size" in z.files else float(np.cbrt(abs(np.linalg.det(world[:3, :3]))))
        on_ground = bool(z["floor_on_ground"]) if "floor_on_ground" in z.files else False
        hull = bool(z["silhouette_carved"]) if "silhouette_carved" in z.files else False
    if occ.ndim != 3 or world.shape != (4, 4):
        raise StageError(f"{VOLUME_FILE}: occupancy must be (X, Y, Z) and world_from_voxel (4, 4)")
    if not occ.any():
        raise StageError("the carved volume is empty: nothing to mesh (was everything carved away?)")
    return Volume(occ, world, voxel, on_ground, hull)


def refine_step(
    root: Path,
    vertices: NDArray[np.float64],
    faces: NDArray[np.integer],
    cfg: MeshConfig,
    voxel: float,
    silhouette_carved: bool,
    progress: ProgressFn,
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """The vertices after the photo-consistent refinement (:mod:`worker.pipeline.refine`) when it
    is on (``auto``: unless the volume is a visual hull's, see ``RefineConfig.enabled``) and the
    workspace has cameras and frames, else as they are; and what it did."""
    why = _skip_photometric(cfg.refine.enabled, silhouette_carved)
    if why is not None:
        return vertices, {"skipped": why}
    from worker.pipeline import refine  # cv2 and the frames: only when refining

    progress(0.6, "refining the surface against the frames")
    try:
        views = refine.workspace_views(root, cfg.refine.views)
    except StageError as e:  # cameras that match no frame: the mesh is still good without
        return vertices, {"skipped": f"no views to refine from: {e}"}
    if views is None:
        return vertices, {"skipped": "the workspace has no calibration/ or frames/"}
    return refine.refine_surface(vertices, faces, views, cfg.refine, voxel)


def net_in_world(
    net: SurfaceNet, world: NDArray[np.float64], scale: NDArray[np.float64] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """(V, 3) world vertices and (F, 3) faces of a net over a grid whose voxel → world transform
    is ``world`` (4, 4), its voxels ``scale`` (3,) times the grid's (a resampled net); a mirroring
    transform flips the faces so that they stay outward."""
    world_from_net = world[:3, :3] * (np.ones(3) if scale is None else scale)[None, :]
    vertices = net.vertices @ world_from_net.T + world[:3, 3]
    faces = net.faces[:, ::-1].copy() if np.linalg.det(world[:3, :3]) < 0 else net.faces
    return vertices, faces


def _skip_photometric(enabled: str, silhouette_carved: bool) -> str | None:
    """Why a step that compares the frames (free-space carving, refinement) is skipped, or
    ``None`` when it runs (``auto``: unless the volume is a visual hull's)."""
    if enabled == "off":
        return "off"
    if enabled == "auto" and silhouette_carved:
        return "auto: the volume was carved from silhouettes (a turntable set on a dark background)"
    return None


def pockets(occupancy: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """(X, Y, Z) bool: the empty voxels of ``occupancy`` closed off from the outside (pockets).
    Empty voxels connect through faces and the box's border counts as outside, as the surface net
    sees them (it pads the grid with empty voxels); no camera sees into a pocket, and left empty
    it gives the mesh an inner surface."""
    return ndimage.binary_fill_holes(occupancy) & ~occupancy


def _clean(occ: NDArray[np.bool_], cfg: MeshConfig, radius: int) -> tuple[NDArray[np.bool_], dict[str, Any]]:
    """The volume after the opening and the small components' removal, and what they removed."""
    occ, opened_voxels = open_volume(occ, radius)
    occ, dropped_components, dropped_voxels = drop_small_components(occ, cfg.min_component_fraction)
    return occ, {
        "opening": {"radius": radius, "voxels_removed": opened_voxels}
        | ({"skipped": "the opening would have removed every voxel"} if opened_voxels is None else {}),
        "dropped_components": dropped_components,
        "dropped_voxels": dropped_voxels,
    }


def freespace_step(
    root: Path,
    carved: NDArray[np.bool_],
    cleaned: NDArray[np.bool_],
    world: NDArray[np.float64],
    cfg: MeshConfig,
    silhouette_carved: bool,
    progress: ProgressFn,
) -> tuple[NDArray[np.bool_] | None, dict[str, Any]]:
    """The carved volume after free-space carving from stereo depth maps
    (:mod:`worker.pipeline.freespace`, the ``cleaned`` volume's surface as the prior depth) when
    it is on and the workspace has cameras and frames, else ``None``; and what it did."""
    why = _skip_photometric(cfg.freespace.enabled, silhouette_carved)
    if why is not None:
        return None, {"skipped": why}
    from worker.pipeline import freespace  # cv2 and the frames: only when carving

    try:
        frames = freespace.workspace_frames(root)
    except StageError as e:  # cameras that match no frame: the carved volume is still good
        return None, {"skipped": f"no frames to compare: {e}"}
    if not frames:
        return None, {"skipped": "the workspace has no calibration/ or frames/"}
    progress(0.1, f"free-space carving from stereo depth maps in {min(cfg.freespace.views, len(frames))} frames")
    surface = net_in_world(surface_net(cleaned, cfg.iterations, cfg.relaxation, cfg.shrink_free), world)
    try:
        return freespace.carve_free_space(
            carved, world, surface, frames, cfg.freespace, None, lambda f, m: progress(0.1 + 0.35 * f, m)
        )
    except StageError as e:  # a frame unreadable or not its camera's size: the carved volume is still good
        return None, {"skipped": f"cannot compare the frames: {e}"}


def run(root: Path, out: Path, cfg: MeshConfig, progress: ProgressFn) -> dict[str, Any]:
    """Mesh ``carve/volume.npz`` into ``surface/surface.npz`` (see the module docstring)."""
    t0 = time.perf_counter()
    volume = _load_volume(root)
    occ, world, voxel, on_ground = volume.occupancy, volume.world_from_voxel, volume.voxel_size, volume.on_ground
    progress(0.05, f"volume {occ.shape[0]}×{occ.shape[1]}×{occ.shape[2]}, {int(occ.sum())} solid voxels")
    radius = cfg.opening_radius(volume.silhouette_carved)
    carved = occ
    occ, cleanup = _clean(carved, cfg, radius)
    t_free = time.perf_counter()
    free, free_report = freespace_step(root, carved, occ, world, cfg, volume.silhouette_carved, progress)
    if free is not None and free_report["references"]:  # no reference: the volume is unchanged
        occ, cleanup = _clean(free, cfg, radius)
    t_free = time.perf_counter() - t_free
    t1 = time.perf_counter()
    progress(0.5, "building and relaxing the surface net")
    net = surface_net(occ, cfg.iterations, cfg.relaxation, cfg.shrink_free)
    t2 = time.perf_counter()
    faces_full = len(net.faces)
    scale = np.ones(3)
    if cfg.max_faces is not None and faces_full > cfg.max_faces:
        progress(0.55, f"resampling the volume for at most {cfg.max_faces} faces (now {faces_full})")
        net, scale = coarsened_net(occ, cfg.max_faces, faces_full, cfg)
        voxel *= float(np.mean(scale))
    floor_faces = 0
    if on_ground and cfg.open_at_ground:
        net, floor_faces = open_floor(net)
    vertices, faces = net_in_world(net, world, scale)
    t3 = time.perf_counter()
    refined = refine_step(root, vertices, faces, cfg, voxel, volume.silhouette_carved, progress)
    vertices = refined[0]
    normals = vertex_normals(vertices, faces)
    t4 = time.perf_counter()
    topo = topology(faces, len(vertices))
    (out / SURFACE_FILE).parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        out / SURFACE_FILE,
        vertices=vertices,
        faces=faces.astype(np.int32),
        normals=normals.astype(np.float32),
        voxel_size=np.float64(voxel),
    )
    progress(1.0, f"{len(vertices)} vertices, {len(faces)} faces")
    return {
        "volume_shape": list(occ.shape),
        "solid_voxels": int(occ.sum()),
        **cleanup,
        "freespace": free_report,
        "well_composed_added_voxels": net.added_voxels,
        "surface_cubes": len(net.vertices),
        "vertices": len(vertices),
        "faces": len(faces),
        "faces_full_resolution": faces_full,
        "open_at_ground": on_ground and cfg.open_at_ground,
        "floor_faces_dropped": floor_faces,
        "resampled_by": [round(float(x), 4) for x in scale],
        "voxel_size": voxel,
        "last_iteration_max_move_voxels": round(net.moved, 6),
        "refine": refined[1],
        "topology": topo,
        "time_s": {
            "cleanup": round(t1 - t0 - t_free, 4),
            "freespace": round(t_free, 4),
            "surface_net": round(t2 - t1, 4),
            "resample": round(t3 - t2, 4),
            "refine": round(t4 - t3, 4),
            "total": round(time.perf_counter() - t0, 4),
        },
    }
