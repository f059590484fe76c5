"""The carving kernels on the GPU: OpenGL 4.3 compute shaders (:mod:`~worker.pipeline.carving.shaders`)
through moderngl, headless over EGL — Mesa's llvmpipe on a machine without a GPU, the vendor
driver on one with a GPU; the same code either way.

Hardware-accelerated carving after Sainz, Bagherzadeh & Susin (SIACG 2002): the per-voxel work
(projection, footprint histograms, depth/shadow maps, the keep/carve decision) runs on the GPU;
the host only sequences the slices of the sweep (:mod:`~worker.pipeline.carving.sweep`) and reads
back one counter array per sweep.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Sequence
from typing import Any

import moderngl
import numpy as np
from numpy.typing import NDArray

from worker.pipeline.carving import shaders
from worker.pipeline.carving.silhouette import hull_blocks
from worker.pipeline.carving.sweep import KernelParams, SliceCounts, slice_order, slice_plane
from worker.pipeline.carving.views import CarveView, camera_table
from worker.pipeline.carving.volume import Grid

MAX_GROUPS = 65_535
"""Work groups per dispatch (GL_MAX_COMPUTE_WORK_GROUP_COUNT[0] on llvmpipe; larger dispatches
are split into chunks of this many)."""


# byte offsets into the work buffer (its layout: the WORK_* defines of shaders._HEADER)
CMD_A, CMD_B, CMD_C = 0, 12, 24
"""The indirect dispatch commands over lists A, B and C."""
LENGTH_A = 36
"""List A's length."""


SILHOUETTE_BLOCK = 8
"""Side (voxels) of the blocks the visual hull is first decided on."""

SILHOUETTE_BATCH = 256
"""Most silhouette views per dispatch (their cameras share one uniform block)."""


@functools.cache
def shared_context() -> moderngl.Context:
    """The process's headless OpenGL ≥ 4.3 context over EGL, created on first use (RuntimeError
    with the reason when there is none). One per process: objects of one standalone context
    cannot be used while another is current, so every carving and rendering object shares it."""
    try:
        return moderngl.create_standalone_context(backend="egl", require=430)  # type: ignore[arg-type]
    except Exception as exc:  # moderngl raises plain Exception subclasses
        raise RuntimeError(f"no OpenGL 4.3 context over EGL: {exc}") from exc


def renderer(ctx: moderngl.Context) -> str:
    """``GL_RENDERER (GL_VERSION)`` of the context, for reports."""
    return f"{ctx.info['GL_RENDERER']} ({ctx.info['GL_VERSION']})"


def is_llvmpipe(ctx: moderngl.Context) -> bool:
    """Whether the context renders on Mesa's llvmpipe (the CPU), where the splats are faster with
    bare atomics (:func:`~worker.pipeline.carving.shaders.source`, ``atomic_only``)."""
    return "llvmpipe" in str(ctx.info["GL_RENDERER"]).lower()


def _set(prog: moderngl.ComputeShader, name: str, value: Any) -> None:
    """Set uniform ``name`` when the compiled program still has it (unused ones are dropped)."""
    with contextlib.suppress(KeyError):
        prog[name] = value


def dispatch(prog: moderngl.ComputeShader, total: int) -> None:
    """Run ``prog`` over ``total`` invocations in chunks of at most :data:`MAX_GROUPS` groups."""
    _set(prog, "total", total)
    per = MAX_GROUPS * shaders.LOCAL_SIZE
    for offset in range(0, total, per):
        _set(prog, "offset", offset)
        groups = -(-min(per, total - offset) // shaders.LOCAL_SIZE)
        prog.run(groups, 1, 1)


def pack_bits(occ: NDArray[np.uint8]) -> bytes:
    """Occupancy (X, Y, Z) → little-endian bit words (voxel n = bit n & 31 of word n >> 5)."""
    bits = np.packbits(occ.reshape(-1).astype(bool), bitorder="little")
    return bits.tobytes() + b"\0" * (-len(bits) % 4)


def unpack_bits(data: bytes, dims: tuple[int, int, int]) -> NDArray[np.uint8]:
    """Inverse of :func:`pack_bits`."""
    n = int(np.prod(dims))
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8), bitorder="little")[:n]
    return np.asarray(bits.reshape(dims), dtype=np.uint8)


def pack_images(images: Sequence[NDArray[np.uint8]]) -> bytes:
    """BGR images (H, W, 3) → one uint32 per pixel, ``B | G << 8 | R << 16``, view-major."""
    a = np.stack(images).astype(np.uint32)
    return np.asarray(a[..., 0] | (a[..., 1] << 8) | (a[..., 2] << 16), dtype=np.uint32).tobytes()


class GLCarver:
    """The GPU backend (a :class:`~worker.pipeline.carving.sweep.CarveBackend`)."""

    def __init__(
        self,
        grid: Grid,
        views: Sequence[CarveView],
        images: Sequence[NDArray[np.uint8]],
        params: KernelParams,
        occupancy: NDArray[np.uint8] | None = None,
        ctx: moderngl.Context | None = None,
        atomic_only: bool | None = None,
    ) -> None:
        """``atomic_only``: splat with bare atomics (default: on llvmpipe only; the depth maps
        are the same either way)."""
        self.ctx = ctx or shared_context()
        self.grid = grid
        self.params = params
        self.views = list(views)
        self.V = len(views)
        self.H, self.W = images[0].shape[:2]
        self.k = params.float32(grid)
        nv, nb = self.V, params.bins
        self.list_capacity = max(
            a * b for a, b in ((grid.dims[0], grid.dims[1]), (grid.dims[0], grid.dims[2]), (grid.dims[1], grid.dims[2]))
        )
        self.atomic_only = is_llvmpipe(self.ctx) if atomic_only is None else atomic_only
        self.programs = {
            name: self.ctx.compute_shader(
                shaders.source(name, nv, nb, self.list_capacity, atomic_only=self.atomic_only)
            )
            for name in (
                "splat_range",
                "splat_list",
                "compact",
                "compact_rows",
                "screen",
                "test",
                "apply",
                "tally",
                "promote",
                "advance",
                "debug_project",
                "debug_hist",
            )
        }
        self.work = self.ctx.buffer(reserve=4 * (12 + 3 * self.list_capacity))
        self._reset_work()
        occ = np.ones(grid.dims, dtype=np.uint8) if occupancy is None else occupancy
        self.occ = self.ctx.buffer(pack_bits(occ))
        self.flags = self.ctx.buffer(reserve=len(pack_bits(occ)))
        self.flags.clear()
        self.listed = self.ctx.buffer(reserve=len(pack_bits(occ)))
        self.listed.clear()
        skip = params.skip_unchanged  # the signatures and tested bits only when used (8 B per voxel)
        self.sig = self.ctx.buffer(reserve=8 * grid.count if skip else 8)
        self.sig.clear()
        self.tested = self.ctx.buffer(reserve=len(pack_bits(occ)) if skip else 4)
        self.tested.clear()
        depth_bytes = self.V * self.H * self.W * 4
        self.d_start = self.ctx.buffer(reserve=depth_bytes)
        self.d_inc = self.ctx.buffer(reserve=depth_bytes)
        self.inf_depth = np.full(self.V * self.H * self.W, np.inf, dtype=np.float32).tobytes()
        self.d_start.write(self.inf_depth)
        self.cams = self.ctx.buffer(camera_table(views).tobytes())
        self.img = self.ctx.buffer(pack_images(images))
        self.counts = self.ctx.buffer(reserve=12 * max(grid.dims) + 12)
        for prog in self.programs.values():
            self._common(prog)

    def _common(self, prog: moderngl.ComputeShader) -> None:
        g = self.grid
        origin = (g.box_min + 0.5 * g.voxel_size).astype(np.float32)
        values: dict[str, Any] = {
            "dims": g.dims,
            "origin": tuple(float(x) for x in origin),
            "vsize": float(np.float32(g.voxel_size)),
            "W": self.W,
            "H": self.H,
            "near": float(self.k["near"]),
            "halfs": float(self.k["halfs"]),
            "ksplat": float(self.k["ksplat"]),
            "kfoot": float(self.k["kfoot"]),
            "dtol": float(self.k["dtol"]),
            "inv255": float(np.float32(1.0 / 255.0)),
            "corr": float(self.k["corr"]),
            "partner": float(self.k["partner"]),
            "minfrac": float(self.k["minfrac"]),
            "ctol": float(self.k["ctol"]),
            "cfloor": float(self.k["cfloor"]),
            "cslope": float(self.k["cslope"]),
            "min_views": self.params.min_views,
            "min_pixels": self.params.min_footprint_pixels,
            "sat": self.params.saturation_level,
            "skip": int(self.params.skip_unchanged),
        }
        for name, value in values.items():
            _set(prog, name, value)

    def _bind(self, target_depth: moderngl.Buffer | None = None, cams: moderngl.Buffer | None = None) -> None:
        self.occ.bind_to_storage_buffer(0)
        self.d_start.bind_to_storage_buffer(1)
        (target_depth or self.d_inc).bind_to_storage_buffer(2)
        self.listed.bind_to_storage_buffer(3)
        (cams or self.cams).bind_to_uniform_block(0)
        self.flags.bind_to_storage_buffer(4)
        self.counts.bind_to_storage_buffer(5)
        self.img.bind_to_storage_buffer(7)
        self.work.bind_to_storage_buffer(8)
        self.sig.bind_to_storage_buffer(9)
        self.tested.bind_to_storage_buffer(10)

    def _reset_work(self) -> None:
        """Empty the three work lists; their dispatch commands to (0, 1, 1)."""
        self.work.write(np.array([0, 1, 1] * 3 + [0] * 3, dtype=np.uint32).tobytes())

    # -- enumerations ---------------------------------------------------------------------

    def _grid_range(self, prog: moderngl.ComputeShader) -> int:
        x, y, z = self.grid.dims
        for name, value in (
            ("base", (0, 0, 0)),
            ("step_r", (1, 0, 0)),
            ("step_p", (0, 1, 0)),
            ("step_q", (0, 0, 1)),
            ("np_", y),
            ("nq", z),
        ):
            _set(prog, name, value)
        return x * y * z

    def _slice_range(self, prog: moderngl.ComputeShader, axis: int, k: int) -> int:
        b, c = (a for a in range(3) if a != axis)
        unit = np.eye(3, dtype=int)
        base = [0, 0, 0]
        base[axis] = k
        for name, value in (
            ("base", tuple(base)),
            ("step_r", (0, 0, 0)),
            ("step_p", tuple(unit[b])),
            ("step_q", tuple(unit[c])),
            ("np_", self.grid.dims[b]),
            ("nq", self.grid.dims[c]),
        ):
            _set(prog, name, value)
        return self.grid.dims[b] * self.grid.dims[c]

    def _rows_range(self, prog: moderngl.ComputeShader, axis: int, k: int) -> int:
        """Enumerate slice ``k`` across x or y (``axis`` 0 or 1) by runs of 32 voxels along z
        (the ``compact_rows`` kernel)."""
        b = 1 - axis
        base = [0, 0, 0]
        base[axis] = k
        chunks = -(-self.grid.dims[2] // 32)
        _set(prog, "base", tuple(base))
        _set(prog, "step_p", tuple(np.eye(3, dtype=int)[b]))
        _set(prog, "nchunks", chunks)
        return self.grid.dims[b] * chunks

    def _compact(self, axis: int, k: int) -> None:
        """List A ← the solid surface voxels of slice ``k`` (by runs along z unless the slice
        is across z)."""
        if axis == 2:
            prog = self.programs["compact"]
            dispatch(prog, self._slice_range(prog, axis, k))
        else:
            prog = self.programs["compact_rows"]
            dispatch(prog, self._rows_range(prog, axis, k))
        self.ctx.memory_barrier()

    # -- the backend ----------------------------------------------------------------------

    def render_start_depth(self) -> None:
        self.d_start.write(self.inf_depth)
        self._bind(target_depth=self.d_start)
        prog = self.programs["splat_range"]
        dispatch(prog, self._grid_range(prog))
        self.ctx.memory_barrier()

    def sweep(self, axis: int, direction: int) -> SliceCounts:
        """Per slice: compact (list A ← the solid surface voxels), then up to ``slice_passes``
        passes of screen (over A, indirect: list C ← those whose signature changed, or all) →
        test (over C, indirect) → tally (count, empty C) → apply (over A: carve, list B ← the
        slice's surface left, list C ← the voxels the carving exposed) → promote (A ← C) →
        advance (counts of A), while a pass exposed voxels; then splat (over B, indirect); a
        memory barrier after each. With more than one pass the host reads list A's length
        after each pass (one small read back)."""
        n = self.grid.dims[axis]
        self.d_inc.write(self.inf_depth)
        self.counts.clear()
        self.flags.clear()
        self.listed.clear()
        self._reset_work()
        self._bind()
        p = self.programs
        screen, test, apply, splat = p["screen"], p["test"], p["apply"], p["splat_list"]
        for prog in (screen, test):
            _set(prog, "axis", axis)
            _set(prog, "dir", direction)
        _set(apply, "axis", axis)
        passes = self.params.slice_passes
        made = np.zeros(n, dtype=np.int64)
        for pos, k in enumerate(slice_order(n, direction)):
            _set(test, "slot", pos)
            _set(p["tally"], "slot", pos)
            for prog in (screen, test):
                _set(prog, "plane", float(slice_plane(self.grid, axis, k)))
            self._compact(axis, k)
            for step in range(passes):
                made[pos] = step + 1
                last = step == passes - 1
                screen.run_indirect(self.work, CMD_A)
                self.ctx.memory_barrier()
                test.run_indirect(self.work, CMD_C)
                self.ctx.memory_barrier()
                p["tally"].run(1, 1, 1)
                self.ctx.memory_barrier()
                _set(apply, "first", int(step == 0))
                apply.run_indirect(self.work, CMD_A)
                self.ctx.memory_barrier()
                if not last:
                    p["promote"].run_indirect(self.work, CMD_C)
                    self.ctx.memory_barrier()
                _set(p["advance"], "carry", int(not last))
                p["advance"].run(1, 1, 1)
                self.ctx.memory_barrier()
                if not last and self._list_a_length() == 0:
                    break
            splat.run_indirect(self.work, CMD_B)
            self.ctx.memory_barrier()
        counts = np.frombuffer(self.counts.read(size=12 * n), dtype=np.uint32).reshape(n, 3).astype(np.int64)
        self.d_start, self.d_inc = self.d_inc, self.d_start
        return SliceCounts(tested=counts[:, 0], evaluated=counts[:, 2], carved=counts[:, 1], passes=made)

    def _list_a_length(self) -> int:
        """The length of work list A (read back)."""
        return int(np.frombuffer(self.work.read(size=4, offset=LENGTH_A), dtype=np.uint32)[0])

    def silhouette_carve(self, views: Sequence[CarveView], masks: NDArray[np.uint8]) -> int:
        """Visual hull pre-carve (the per-voxel test of :meth:`NumpyCarver.silhouette_carve
        <worker.pipeline.carving.kernels_numpy.NumpyCarver.silhouette_carve>`, with the same
        result): whole blocks are decided on the host (:func:`~worker.pipeline.carving.silhouette.hull_blocks`),
        the voxels of the others tested on the GPU against the views their block straddles.
        Returns the voxels carved."""
        if masks.shape[1:] != (self.H, self.W):
            raise ValueError(f"masks of {masks.shape[1:]} for frames of {(self.H, self.W)}")
        before = self.solid_count()
        for start in range(0, len(views), SILHOUETTE_BATCH):
            self._silhouette_batch(views[start : start + SILHOUETTE_BATCH], masks[start : start + SILHOUETTE_BATCH])
        return before - self.solid_count()

    def _silhouette_batch(self, views: Sequence[CarveView], masks: NDArray[np.uint8]) -> None:
        block = SILHOUETTE_BLOCK
        carved, bits = hull_blocks(self.grid, views, masks, block)
        if carved.any():
            occ = self.occupancy()
            full = np.repeat(np.repeat(np.repeat(carved, block, 0), block, 1), block, 2)
            x, y, z = self.grid.dims
            occ[full[:x, :y, :z]] = 0
            self.occ.write(pack_bits(occ))
        data = masks.astype(np.uint8).tobytes()
        mask_buf = self.ctx.buffer(data + b"\0" * (-len(data) % 4))
        cam_buf = self.ctx.buffer(camera_table(views).tobytes())
        bit_buf = self.ctx.buffer(bits.tobytes())
        prog = self.ctx.compute_shader(
            shaders.source("silhouette", self.V, self.params.bins, self.list_capacity, ncam=len(views))
        )
        self._common(prog)
        _set(prog, "block", block)
        self._bind(cams=cam_buf)
        mask_buf.bind_to_storage_buffer(7)
        bit_buf.bind_to_storage_buffer(4)
        dispatch(prog, self._grid_range(prog))
        self.ctx.memory_barrier()
        for obj in (mask_buf, cam_buf, bit_buf, prog):
            obj.release()

    def occupancy(self) -> NDArray[np.uint8]:
        return unpack_bits(self.occ.read(), self.grid.dims)

    def solid_count(self) -> int:
        return int(self.occupancy().sum())

    # -- access for the tests (NumPy-reference agreement) ----------------------------------

    def depth_maps(self, which: str = "start") -> NDArray[np.float32]:
        """(V, H, W) float32 copy of ``D_start`` or ``D_inc``."""
        buf = self.d_start if which == "start" else self.d_inc
        return np.frombuffer(buf.read(), dtype=np.float32).reshape(self.V, self.H, self.W).copy()

    def set_depth_maps(self, start: NDArray[np.float32], inc: NDArray[np.float32]) -> None:
        """Replace both depth map sets (V, H, W) float32."""
        self.d_start.write(np.ascontiguousarray(start, dtype=np.float32).tobytes())
        self.d_inc.write(np.ascontiguousarray(inc, dtype=np.float32).tobytes())

    def unpack_listed(self) -> NDArray[np.uint8]:
        """(X, Y, Z) uint8 copy of the listed bits (the voxels put in a work list this sweep)."""
        return unpack_bits(self.listed.read(), self.grid.dims)

    def signatures(self) -> tuple[NDArray[np.uint32], NDArray[np.uint8]]:
        """(X, Y, Z, 2) uint32 copy of the signatures stored at the voxels' last tests (0, 0:
        never tested) and the (X, Y, Z) uint8 tested bits (all zero without ``skip_unchanged``)."""
        if not self.params.skip_unchanged:
            return np.zeros((*self.grid.dims, 2), dtype=np.uint32), np.zeros(self.grid.dims, dtype=np.uint8)
        sig = np.frombuffer(self.sig.read(), dtype=np.uint32).reshape(*self.grid.dims, 2).copy()
        return sig, unpack_bits(self.tested.read(), self.grid.dims)

    def project_grid(self) -> NDArray[np.float32]:
        """(X·Y·Z, V, 4) float32 ``(u, v, z, ok)`` of every voxel centre in every view."""
        prog = self.programs["debug_project"]
        total = self._grid_range(prog)
        out = self.ctx.buffer(reserve=total * self.V * 16)
        self._bind()
        out.bind_to_storage_buffer(6)
        dispatch(prog, total)
        self.ctx.memory_barrier()
        result = np.frombuffer(out.read(), dtype=np.float32).reshape(total, self.V, 4).copy()
        out.release()
        return result

    def slice_histograms(self, axis: int, k: int, direction: int) -> NDArray[np.float32]:
        """(N, V, 3·bins + 5) float32 for every voxel of slice ``k`` (slice order, solid or not):
        the normalised footprint histogram, the mean colour (3), the clipped channels (bits) and
        the pixel count, with the sweep's choice of depth map per view."""
        prog = self.programs["debug_hist"]
        nh = 3 * self.params.bins
        _set(prog, "axis", axis)
        _set(prog, "dir", direction)
        _set(prog, "plane", float(slice_plane(self.grid, axis, k)))
        total = self._slice_range(prog, axis, k)
        out = self.ctx.buffer(reserve=total * self.V * (nh + 5) * 4)
        self._bind()
        out.bind_to_storage_buffer(6)
        dispatch(prog, total)
        self.ctx.memory_barrier()
        result = np.frombuffer(out.read(), dtype=np.float32).reshape(total, self.V, nh + 5).copy()
        out.release()
        return result

    def slice_decisions(self, axis: int, k: int, direction: int) -> NDArray[np.uint8]:
        """Run the test kernel on every surface voxel of slice ``k`` without carving (no
        signature read or stored); returns the carve flags (X, Y, Z)."""
        self.flags.clear()
        self.counts.clear()
        self._reset_work()
        self._bind()
        screen, test = self.programs["screen"], self.programs["test"]
        _set(test, "slot", 0)
        _set(screen, "skip", 0)
        for prog in (screen, test):
            _set(prog, "axis", axis)
            _set(prog, "dir", direction)
            _set(prog, "plane", float(slice_plane(self.grid, axis, k)))
        self._compact(axis, k)
        screen.run_indirect(self.work, CMD_A)
        self.ctx.memory_barrier()
        _set(screen, "skip", int(self.params.skip_unchanged))
        test.run_indirect(self.work, CMD_C)
        self.ctx.memory_barrier()
        flags = unpack_bits(self.flags.read(), self.grid.dims)
        self.flags.clear()
        self._reset_work()
        return flags

    def release(self) -> None:
        """Free the GPU buffers and programs (the context stays)."""
        for obj in (
            self.occ,
            self.flags,
            self.listed,
            self.d_start,
            self.d_inc,
            self.cams,
            self.img,
            self.counts,
            self.work,
            self.sig,
            self.tested,
        ):
            obj.release()
        for prog in self.programs.values():
            prog.release()
