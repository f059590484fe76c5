"""NumPy reference of the carving kernels (the shaders of :mod:`worker.pipeline.carving.gl`),
and a :class:`worker.pipeline.carving.sweep.CarveBackend` built on them.

Every kernel computes in float32, operation for operation in the shaders' order (their
arithmetic is marked ``precise``, so neither side fuses or reorders), which lets the tests ask
for identical results rather than close ones. Slow (Python loops over views and footprint
offsets, vectorised over voxels): meant for small grids, tests and debugging.

Kernels (per view ``v`` with float32 camera row ``cams[v]``, see
:func:`worker.pipeline.carving.views.camera_table`):

* **projection**: ``p = R X + t``; ``z = p_z``; ``(x, y) = (p_x, p_y) / z``;
  ``d = 1 + k1 r² + k2 r⁴``; ``(u, v) = f d (x, y) + (cx, cy)``; usable when ``z > near``
  (half a voxel). The centre pixel is ``(⌊u + ½⌋, ⌊v + ½⌋)``.
* **footprint / splat square**: half-side ``h = k f / z`` (``k`` = ``kfoot`` or ``ksplat``);
  pixels ``⌈u − h⌉ … ⌊u + h⌋`` (the centre pixel alone when that is empty), clipped to the image;
  footprints are sampled with stride ``⌈n / 8⌉`` per axis.
* **face test**: a camera can see a surface voxel only through an exposed face that faces it
  (camera beyond the face's plane, the neighbour behind the face empty); views without one skip
  the voxel (in splats and tests alike).
* **depth map**: per pixel the minimum ``z`` of the surface voxels whose splat covers it
  (``+inf`` elsewhere).
* **histogram**: a view sees the voxel when it passes the face test, its centre pixel is in the image and not occluded
  (``depth ≥ z − dtol``); the unoccluded footprint pixels, colour ``min(byte / 255 · gain, 1)``,
  are binned linearly into ``bins`` bins per channel (bin centres at ``(b + ½) / bins``: bin
  ``b`` gets ``max(0, 1 − |pos − b|)`` with ``pos = clamp(colour · bins − ½, 0, bins − 1)``); the
  concatenated histogram is made zero-mean and unit-norm, so that a dot product is the Pearson
  correlation (OpenCV's ``HISTCMP_CORREL``); the same colours, summed in the same order and
  divided by the pixel count, give the footprint's mean colour. A channel is *clipped* in the
  view (bit ``ch`` of a 3-bit mask) when some footprint pixel's byte is at least ``sat`` or its
  colour reached 1 after the gain (``sat`` ≤ 255; 256: never): its mean is then only a lower
  bound of what an unclipped sensor would have recorded.
* **decision**: with ``n`` seeing views (at least ``min_footprint_pixels`` pixels each), the voxel
  is kept when ``n < min_views``; else view ``i`` is consistent when it agrees — correlates
  (``r ≥ corr``) and has mean colours within ``tol`` in every channel, ``d = m_i − m_j ≤ tol``
  unless ``j`` is clipped there and ``−d ≤ tol`` unless ``i`` is (intervals ``[m, ∞)`` for
  clipped means: censored values, which HDR radiometry leaves out for the same reason, Debevec &
  Malik, SIGGRAPH 1997) — with at least ``⌈partner · (n − 1)⌉`` others, and the voxel is kept
  when ``consistent ≥ minfrac · n``. The threshold, the same in the three channels, follows the
  pair's brightness ``l`` (the largest channel of the brighter mean, ``max_ch max(m_i, m_j)``):
  ``tol = min(ctol, cfloor + cslope · l)`` (``ctol`` at every level with the scaling off:
  ``cfloor = ctol``, ``cslope = 0``), as texture contrast, in bytes, scales with the light a
  surface gets (a cast shadow's texture is about half as strong as the sunlit one's in bytes);
  the largest channel, so that a channel dark by the surface's hue (the blue of a yellow stone)
  keeps the threshold of its light.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.carving.sweep import (
    MAX_FOOTPRINT,
    SIGNATURE_KEYS,
    SIGNATURE_MIX,
    SIGNATURE_SEEDS,
    KernelParams,
    SliceCounts,
    slice_order,
    slice_plane,
)
from worker.pipeline.carving.views import CarveView, camera_table
from worker.pipeline.carving.volume import Grid

F32 = np.float32
INV255 = F32(1.0 / 255.0)
INF = F32(np.inf)


def voxel_centres(grid: Grid, ijk: NDArray[np.int64]) -> NDArray[np.float32]:
    """(N, 3) float32 centres of the voxel indices ``ijk`` (N, 3), as the shaders compute them."""
    origin = (grid.box_min + 0.5 * grid.voxel_size).astype(F32)
    s = F32(grid.voxel_size)
    return np.asarray(origin[None, :] + ijk.astype(F32) * s, dtype=F32)


def project(
    cam: NDArray[np.float32], X: NDArray[np.float32], near: np.float32
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_]]:
    """``(u, v, z, ok)`` (N,) each of the (N, 3) float32 points ``X`` in the view with float32
    camera row ``cam`` (``ok``: ``z > near``)."""
    x, y, w = X[:, 0], X[:, 1], X[:, 2]
    px = cam[0] * x + cam[1] * y + cam[2] * w + cam[9]
    py = cam[3] * x + cam[4] * y + cam[5] * w + cam[10]
    pz = cam[6] * x + cam[7] * y + cam[8] * w + cam[11]
    ok = pz > near
    z = np.where(ok, pz, F32(1.0))
    xn, yn = px / z, py / z
    r2 = xn * xn + yn * yn
    d = F32(1.0) + cam[15] * r2 + cam[16] * r2 * r2
    fd = cam[12] * d
    return fd * xn + cam[13], fd * yn + cam[14], pz, np.asarray(ok, dtype=bool)


def centre_pixel(u: NDArray[np.float32]) -> NDArray[np.int64]:
    """The pixel ``⌊u + ½⌋`` containing coordinate ``u`` (OpenCV convention)."""
    return np.floor(u + F32(0.5)).astype(np.int64)


def pixel_range(
    u: NDArray[np.float32], h: NDArray[np.float32], size: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """First and last pixel (N,) of the square ``[u − h, u + h]`` along one image axis of ``size``
    pixels (the centre pixel when no pixel centre falls inside), clipped to the image (may come
    out empty, ``first > last``, when the square lies outside)."""
    lo = np.ceil(u - h).astype(np.int64)
    hi = np.floor(u + h).astype(np.int64)
    empty = hi < lo
    c = centre_pixel(u)
    lo = np.where(empty, c, lo)
    hi = np.where(empty, c, hi)
    return np.maximum(lo, 0), np.minimum(hi, size - 1)


def neighbour_bits(occ: NDArray[np.bool_], ijk: NDArray[np.int64]) -> NDArray[np.int64]:
    """(N,) neighbour bits of the voxels ``ijk`` (N, 3): bit ``2a`` set when the ``+a``
    neighbour is solid, bit ``2a + 1`` for the ``−a`` one (outside the grid counts as empty)."""
    dims = np.array(occ.shape)
    bits = np.zeros(len(ijk), dtype=np.int64)
    for axis in range(3):
        for j, step in enumerate((1, -1)):
            n = ijk.copy()
            n[:, axis] += step
            inside = (n[:, axis] >= 0) & (n[:, axis] < dims[axis])
            filled = np.zeros(len(ijk), dtype=bool)
            filled[inside] = occ[n[inside, 0], n[inside, 1], n[inside, 2]]
            bits |= filled.astype(np.int64) << (2 * axis + j)
    return bits


def surface_of(occ: NDArray[np.bool_], ijk: NDArray[np.int64]) -> NDArray[np.bool_]:
    """(N,) whether each voxel ``ijk`` (N, 3) has an empty 6-neighbour (outside counts as empty)."""
    return np.asarray(neighbour_bits(occ, ijk) != 63, dtype=bool)


def faces_open(
    cam: NDArray[np.float32], X: NDArray[np.float32], nb6: NDArray[np.int64], halfs: np.float32
) -> NDArray[np.bool_]:
    """(N,) whether the camera can see each voxel (centre ``X`` (N, 3), neighbour bits ``nb6``)
    through an exposed face: a face toward the camera (the camera beyond the face's plane) whose
    neighbour is empty. When none is, every ray to the voxel crosses a solid neighbour first."""
    out = np.zeros(len(X), dtype=bool)
    for a in range(3):
        d = cam[22 + a] - X[:, a]
        out |= (d > halfs) & ((nb6 >> (2 * a)) & 1 == 0)
        out |= (d < -halfs) & ((nb6 >> (2 * a + 1)) & 1 == 0)
    return out


def slice_voxels(occ: NDArray[np.bool_], axis: int, k: int) -> NDArray[np.int64]:
    """(N, 3) indices of the solid voxels of slice ``k`` along ``axis``, in the shaders' order."""
    ijk = np.argwhere(np.take(occ, k, axis=axis))
    return np.insert(ijk, axis, k, axis=1).astype(np.int64)


@dataclass(frozen=True)
class Footprints:
    """The sampled footprints of the voxels a view sees (the shaders' ``footprint``): ``idx``
    (M,) the seeing voxels' rows among those asked about; per seeing voxel the pixel range
    ``x0 … x1``, ``y0 … y1`` (M,) int64 sampled with strides ``sx``, ``sy`` (M,), and the depth
    ``zlim`` (M,) float32 below which a pixel is occluded."""

    idx: NDArray[np.int64]
    x0: NDArray[np.int64]
    x1: NDArray[np.int64]
    y0: NDArray[np.int64]
    y1: NDArray[np.int64]
    sx: NDArray[np.int64]
    sy: NDArray[np.int64]
    zlim: NDArray[np.float32]

    def visible_samples(
        self, depth: NDArray[np.float32]
    ) -> Iterator[tuple[int, NDArray[np.bool_], NDArray[np.int64], NDArray[np.int64]]]:
        """For each footprint sample ``j = 8 jy + jx`` in the shaders' order: ``(j, m, y, x)``
        with ``m`` (M,) the footprints whose sample is inside their range and not occluded in
        ``depth`` (H, W) and ``y``, ``x`` (M,) its pixel; samples that no footprint has are left out."""
        for jy in range(MAX_FOOTPRINT):
            y = self.y0 + jy * self.sy
            for jx in range(MAX_FOOTPRINT):
                x = self.x0 + jx * self.sx
                m = (y <= self.y1) & (x <= self.x1)
                m[m] &= depth[y[m], x[m]] >= self.zlim[m]
                if m.any():
                    yield jy * MAX_FOOTPRINT + jx, m, y, x


def sig_mix(x: NDArray[np.uint32]) -> NDArray[np.uint32]:
    """The signature rounds' 32-bit integer mix (the shaders' ``sig_mix``), (N,) uint32."""
    m0, m1 = (np.uint32(m) for m in SIGNATURE_MIX)
    x = x ^ (x >> np.uint32(16))
    x = x * m0
    x = x ^ (x >> np.uint32(15))
    x = x * m1
    return np.asarray(x ^ (x >> np.uint32(16)), dtype=np.uint32)


def mix_signature(h: NDArray[np.uint32], masks: NDArray[np.uint32]) -> NDArray[np.uint32]:
    """One view's step of the signature: ``h`` (N, 2) uint32 with that view's masks (N, 2)
    uint32 (bits 0–31, 32–63) XORed in and three Feistel rounds (the shaders' ``signature``);
    a new array."""
    k0, k1, k2 = (np.uint32(k) for k in SIGNATURE_KEYS)
    a = h[:, 0] ^ masks[:, 0]
    b = h[:, 1] ^ masks[:, 1]
    a = a + sig_mix(b ^ k0)
    b = b ^ sig_mix(a ^ k1)
    a = a + sig_mix(b ^ k2)
    return np.stack([a, b], axis=1)


class NumpyCarver:
    """The reference backend: the kernels above over an occupancy held in a NumPy array."""

    def __init__(
        self,
        grid: Grid,
        views: Sequence[CarveView],
        images: Sequence[NDArray[np.uint8]],
        params: KernelParams,
        occupancy: NDArray[np.uint8] | None = None,
    ) -> None:
        self.grid = grid
        self.params = params
        self.cams = camera_table(views)
        self.images = np.stack(images).astype(np.uint8)
        self.V, self.H, self.W = self.images.shape[:3]
        self.k = params.float32(grid)
        self.occ = np.ones(grid.dims, dtype=bool) if occupancy is None else occupancy.astype(bool).copy()
        self.d_start = np.full((self.V, self.H, self.W), INF, dtype=F32)
        self.d_inc = self.d_start.copy()
        self.sig = np.zeros((*grid.dims, 2), dtype=np.uint32)
        """(X, Y, Z, 2) the signature stored at each voxel's last test (0, 0: never tested)."""
        self.tested = np.zeros(grid.dims, dtype=bool)
        """(X, Y, Z) whether a signature is stored."""

    # -- kernels --------------------------------------------------------------------------

    def splat(self, target: NDArray[np.float32], ijk: NDArray[np.int64]) -> None:
        """Splat the voxels ``ijk`` into the depth maps ``target`` (V, H, W) (minimum depth)."""
        X = voxel_centres(self.grid, ijk)
        nb6 = neighbour_bits(self.occ, ijk)
        for v in range(self.V):
            cam = self.cams[v]
            u, w, z, ok = project(cam, X, self.k["near"])
            ok &= faces_open(cam, X, nb6, self.k["halfs"])
            u, w, z = u[ok], w[ok], z[ok]
            h = self.k["ksplat"] * cam[12] / z
            x0, x1 = pixel_range(u, h, self.W)
            y0, y1 = pixel_range(w, h, self.H)
            flat = target[v].reshape(-1)
            span_y = int((y1 - y0).max(initial=-1)) + 1
            span_x = int((x1 - x0).max(initial=-1)) + 1
            for dy in range(span_y):
                for dx in range(span_x):
                    y, x = y0 + dy, x0 + dx
                    m = (y <= y1) & (x <= x1)
                    np.minimum.at(flat, y[m] * self.W + x[m], z[m])

    def footprints(
        self, v: int, X: NDArray[np.float32], nb6: NDArray[np.int64], depth: NDArray[np.float32]
    ) -> Footprints:
        """The sampled footprints in view ``v`` of the surface voxels at ``X`` (N, 3) with
        neighbour bits ``nb6`` (N,) that it sees, with the occlusion test against ``depth`` (H, W)."""
        cam = self.cams[v]
        u, w, z, ok = project(cam, X, self.k["near"])
        ok &= faces_open(cam, X, nb6, self.k["halfs"])
        px, py = centre_pixel(u), centre_pixel(w)
        ok &= (px >= 0) & (py >= 0) & (px < self.W) & (py < self.H)
        zlim = z - self.k["dtol"]
        ok[ok] &= depth[py[ok], px[ok]] >= zlim[ok]
        idx = np.flatnonzero(ok)
        u, w, z, zlim = u[idx], w[idx], z[idx], zlim[idx]
        h = self.k["kfoot"] * cam[12] / z
        x0, x1 = pixel_range(u, h, self.W)
        y0, y1 = pixel_range(w, h, self.H)
        sx = (x1 - x0 + MAX_FOOTPRINT) // MAX_FOOTPRINT
        sy = (y1 - y0 + MAX_FOOTPRINT) // MAX_FOOTPRINT
        return Footprints(idx, x0, x1, y0, y1, sx, sy, zlim)

    def view_masks(
        self, v: int, X: NDArray[np.float32], nb6: NDArray[np.int64], depth: NDArray[np.float32]
    ) -> NDArray[np.uint32]:
        """(N, 2) uint32: the footprint samples of each voxel (as in :meth:`footprints`) that
        view ``v`` sees, as bits ``8 jy + jx`` of 64 (0 where it does not see the voxel)."""
        out = np.zeros((len(X), 2), dtype=np.uint32)
        fp = self.footprints(v, X, nb6, depth)
        for j, m, _y, _x in fp.visible_samples(depth):
            out[fp.idx[m], j // 32] |= np.uint32(1 << (j % 32))
        return out

    def signatures(self, ijk: NDArray[np.int64], axis: int, direction: int, plane: np.float32) -> NDArray[np.uint32]:
        """(N, 2) uint32 visibility signatures of the surface voxels ``ijk`` of the slice at
        ``plane`` during a sweep (:mod:`~worker.pipeline.carving.sweep`)."""
        X = voxel_centres(self.grid, ijk)
        nb6 = neighbour_bits(self.occ, ijk)
        h = np.tile(np.array(SIGNATURE_SEEDS, dtype=np.uint32), (len(ijk), 1))
        for v in range(self.V):
            depth = self.d_inc[v] if self.swept_side(v, axis, direction, plane) else self.d_start[v]
            h = mix_signature(h, self.view_masks(v, X, nb6, depth))
        return h

    def view_histograms(
        self, v: int, X: NDArray[np.float32], nb6: NDArray[np.int64], depth: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int64], NDArray[np.int64]]:
        """Normalised footprint histograms (N, 3·bins) float32 of the surface voxels at ``X``
        (N, 3) with neighbour bits ``nb6`` (N,) in view ``v``, with the occlusion test against
        ``depth`` (H, W), their mean colours (N, 3) float32 (0–1, BGR), their pixel counts (N,)
        (0 where the view does not see the voxel) and their clipped channels (N,) int64 (bit
        ``ch``: some footprint pixel saturated in channel ``ch``)."""
        nb = self.params.bins
        cam = self.cams[v]
        n = len(X)
        hist = np.zeros((n, 3 * nb), dtype=F32)
        mean = np.zeros((n, 3), dtype=F32)
        count = np.zeros(n, dtype=np.int64)
        clip = np.zeros(n, dtype=np.int64)
        fp = self.footprints(v, X, nb6, depth)
        idx = fp.idx
        if len(idx) == 0:
            return hist, mean, count, clip
        gain = cam[19:22]
        nbf = F32(nb)
        sub = hist[idx]
        csum = mean[idx]
        cnt = np.zeros(len(idx), dtype=np.int64)
        bits = np.zeros(len(idx), dtype=np.int64)
        sat = self.params.saturation_level
        rows = np.arange(len(idx))
        image = self.images[v]
        for _j, m, y, x in fp.visible_samples(depth):
            r = rows[m]
            pix = image[y[m], x[m]]
            for ch in range(3):
                col = np.minimum(pix[:, ch].astype(F32) * INV255 * gain[ch], F32(1.0))
                csum[r, ch] += col
                if sat <= 255:
                    bits[r] |= ((pix[:, ch] >= sat) | (col >= F32(1.0))).astype(np.int64) << ch
                pos = np.clip(col * nbf - F32(0.5), F32(0.0), nbf - F32(1.0))
                for b in range(nb):
                    sub[r, ch * nb + b] += np.maximum(F32(0.0), F32(1.0) - np.abs(pos - F32(b)))
            cnt[r] += 1
        hist[idx] = normalise(sub)
        mean[idx] = csum / np.maximum(cnt, 1).astype(F32)[:, None]
        count[idx] = cnt
        clip[idx] = bits
        return hist, mean, count, clip

    def decide(
        self,
        hist: NDArray[np.float32],
        mean: NDArray[np.float32],
        valid: NDArray[np.bool_],
        clip: NDArray[np.int64] | None = None,
    ) -> NDArray[np.bool_]:
        """Keep (N,) from the normalised histograms (N, V, 3·bins), the mean colours (N, V, 3),
        the seeing views (N, V) and their clipped channels (N, V) (``None``: none clipped)."""
        return decide(hist, mean, valid, self.params, self.k, clip)

    def test_voxels(self, ijk: NDArray[np.int64], axis: int, direction: int, plane: np.float32) -> NDArray[np.bool_]:
        """Keep (N,) for the surface voxels ``ijk`` of the slice at ``plane`` during a sweep."""
        X = voxel_centres(self.grid, ijk)
        nb6 = neighbour_bits(self.occ, ijk)
        hist = np.zeros((len(ijk), self.V, 3 * self.params.bins), dtype=F32)
        mean = np.zeros((len(ijk), self.V, 3), dtype=F32)
        valid = np.zeros((len(ijk), self.V), dtype=bool)
        clip = np.zeros((len(ijk), self.V), dtype=np.int64)
        for v in range(self.V):
            depth = self.d_inc[v] if self.swept_side(v, axis, direction, plane) else self.d_start[v]
            hist[:, v], mean[:, v], count, clip[:, v] = self.view_histograms(v, X, nb6, depth)
            valid[:, v] = count >= self.params.min_footprint_pixels
        return self.decide(hist, mean, valid, clip)

    def swept_side(self, v: int, axis: int, direction: int, plane: np.float32) -> bool:
        """Whether camera ``v`` lies on the already-swept side of the slice at ``plane``."""
        return bool((self.cams[v, 22 + axis] - plane) * F32(direction) < F32(0.0))

    # -- the backend ----------------------------------------------------------------------

    def surface_voxels(self, ijk: NDArray[np.int64]) -> NDArray[np.int64]:
        return ijk[surface_of(self.occ, ijk)]

    def render_start_depth(self) -> None:
        self.d_start = np.full((self.V, self.H, self.W), INF, dtype=F32)
        ijk = np.argwhere(self.occ).astype(np.int64)
        self.splat(self.d_start, self.surface_voxels(ijk))

    def sweep(self, axis: int, direction: int) -> SliceCounts:
        n = self.grid.dims[axis]
        counts = SliceCounts(*(np.zeros(n, dtype=np.int64) for _ in range(4)))
        self.d_inc = np.full((self.V, self.H, self.W), INF, dtype=F32)
        listed = np.zeros(self.grid.dims, dtype=bool)  # the voxels put in a pass this sweep
        for pos, k in enumerate(slice_order(n, direction)):
            ijk = self.surface_voxels(slice_voxels(self.occ, axis, k))
            plane = slice_plane(self.grid, axis, k)
            for _ in range(self.params.slice_passes):
                counts.passes[pos] += 1  # as on the GPU, where the first pass runs over any list
                if not len(ijk):
                    break
                listed[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
                gone, evaluated = self.carve_pass(ijk, axis, direction, plane)
                counts.tested[pos] += len(ijk)
                counts.evaluated[pos] += evaluated
                counts.carved[pos] += len(gone)
                ijk = exposed_in_slice(self.occ, listed, gone, axis)
                if not len(ijk):
                    break
            self.splat(self.d_inc, self.surface_voxels(slice_voxels(self.occ, axis, k)))
        self.d_start = self.d_inc
        return counts

    def carve_pass(
        self, ijk: NDArray[np.int64], axis: int, direction: int, plane: np.float32
    ) -> tuple[NDArray[np.int64], int]:
        """Test the surface voxels ``ijk`` (N, 3) of the slice at ``plane`` (with
        ``skip_unchanged``, only those whose signature changed) and carve those that fail;
        returns the carved ones (M, 3) and the number tested."""
        if self.params.skip_unchanged:
            h = self.signatures(ijk, axis, direction, plane)
            i, j, w = ijk[:, 0], ijk[:, 1], ijk[:, 2]
            changed = ~self.tested[i, j, w] | np.any(self.sig[i, j, w] != h, axis=1)
            self.sig[i[changed], j[changed], w[changed]] = h[changed]
            self.tested[i[changed], j[changed], w[changed]] = True
            ijk = ijk[changed]
        gone = ijk[~self.test_voxels(ijk, axis, direction, plane)] if len(ijk) else ijk
        self.occ[gone[:, 0], gone[:, 1], gone[:, 2]] = False
        return gone, len(ijk)

    def silhouette_carve(self, views: Sequence[CarveView], masks: NDArray[np.uint8]) -> int:
        """Visual hull: carve every voxel whose centre projects inside some view's image but
        outside its mask ``masks`` (S, H, W) uint8 (0 = background). Returns the voxels carved."""
        cams = camera_table(views)
        ijk = np.argwhere(self.occ).astype(np.int64)
        X = voxel_centres(self.grid, ijk)
        out = np.zeros(len(ijk), dtype=bool)
        h, w = masks.shape[1:]
        for s in range(len(cams)):
            u, v, _z, ok = project(cams[s], X, self.k["near"])
            px, py = centre_pixel(u), centre_pixel(v)
            ok &= (px >= 0) & (py >= 0) & (px < w) & (py < h)
            hit = np.zeros(len(ijk), dtype=bool)
            hit[ok] = masks[s, py[ok], px[ok]] == 0
            out |= hit
        gone = ijk[out]
        self.occ[gone[:, 0], gone[:, 1], gone[:, 2]] = False
        return int(out.sum())

    def occupancy(self) -> NDArray[np.uint8]:
        return self.occ.astype(np.uint8)

    def solid_count(self) -> int:
        return int(self.occ.sum())


def exposed_in_slice(
    occ: NDArray[np.bool_], listed: NDArray[np.bool_], gone: NDArray[np.int64], axis: int
) -> NDArray[np.int64]:
    """(M, 3) the solid voxels not yet ``listed`` (X, Y, Z) bool that are in-slice 6-neighbours
    (not along ``axis``) of the just carved voxels ``gone`` (N, 3): the surface the carving
    exposed in the slice, in index order."""
    dims = np.array(occ.shape)
    found = np.zeros(occ.shape, dtype=bool)
    for a in range(3):
        if a == axis:
            continue
        for step in (1, -1):
            nb = gone.copy()
            nb[:, a] += step
            nb = nb[(nb[:, a] >= 0) & (nb[:, a] < dims[a])]
            found[nb[:, 0], nb[:, 1], nb[:, 2]] = True
    return np.argwhere(found & occ & ~listed).astype(np.int64)


def normalise(hist: NDArray[np.float32]) -> NDArray[np.float32]:
    """Zero-mean, unit-norm rows of (N, B) float32 histograms (zero rows stay zero), summing
    bin by bin in order as the shader does."""
    nbins = hist.shape[1]
    mean = np.zeros(len(hist), dtype=F32)
    for b in range(nbins):
        mean += hist[:, b]
    mean = mean / F32(nbins)
    centred = hist - mean[:, None]
    ss = np.zeros(len(hist), dtype=F32)
    for b in range(nbins):
        ss += centred[:, b] * centred[:, b]
    norm = np.sqrt(ss)
    good = norm > F32(1e-20)
    out = np.zeros_like(centred)
    out[good] = centred[good] / norm[good, None]
    return out


def colour_tolerance(level: NDArray[np.float32], k: dict[str, np.float32]) -> NDArray[np.float32]:
    """The mean-colour threshold (0–1 scale, same shape) at the footprint pairs' brightness
    ``level`` (any shape, float32, 0–1): ``min(ctol, cfloor + cslope · level)`` (module
    docstring)."""
    return np.minimum(k["ctol"], k["cfloor"] + k["cslope"] * level)


def decide(
    hist: NDArray[np.float32],
    mean: NDArray[np.float32],
    valid: NDArray[np.bool_],
    params: KernelParams,
    k: dict[str, np.float32],
    clip: NDArray[np.int64] | None = None,
) -> NDArray[np.bool_]:
    """The keep/carve decision (module docstring) for N voxels: ``hist`` (N, V, B) normalised
    histograms, ``mean`` (N, V, 3) mean footprint colours, ``valid`` (N, V) the views that see
    each voxel, ``clip`` (N, V) int64 their clipped channels (bit ``ch``; ``None``: none);
    returns keep (N,) bool."""
    n_vox, n_views, nbins = hist.shape
    r = np.zeros((n_vox, n_views, n_views), dtype=F32)
    for b in range(nbins):
        r += hist[:, :, None, b] * hist[:, None, :, b]
    d = mean[:, :, None, :] - mean[:, None, :, :]  # (N, V, V, 3): m_i − m_j
    bits = np.zeros((n_vox, n_views), dtype=np.int64) if clip is None else clip
    clipped = ((bits[:, :, None] >> np.arange(3)) & 1).astype(bool)  # (N, V, 3)
    level = np.max(np.maximum(mean[:, :, None, :], mean[:, None, :, :]), axis=3)  # (N, V, V)
    tol = colour_tolerance(level, k)[..., None]
    # m_i − m_j ≤ tol unless j's channel is clipped (its value may be higher), and vice versa
    up = (d <= tol) | clipped[:, None, :, :]
    down = (-d <= tol) | clipped[:, :, None, :]
    colour_ok = np.all(up & down, axis=3)
    pair = valid[:, :, None] & valid[:, None, :] & ~np.eye(n_views, dtype=bool)[None]
    agree = np.sum(pair & (r >= k["corr"]) & colour_ok, axis=2)
    n = valid.sum(axis=1)
    need = np.ceil(k["partner"] * (n - 1).astype(F32)).astype(np.int64)
    good = np.sum(valid & (agree >= need[:, None]), axis=1)
    return np.asarray((n < params.min_views) | (good.astype(F32) >= k["minfrac"] * n.astype(F32)), dtype=bool)
