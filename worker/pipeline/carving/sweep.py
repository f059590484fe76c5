"""The progressive plane sweep of Sainz, Bagherzadeh & Susin ("Hardware accelerated voxel
carving", SIACG 2002; Sainz et al., EG 2003 §2.2), the driver shared by both kernel backends.

Space carving (Kutulakos & Seitz, "A theory of shape by space carving", IJCV 2000) removes the
voxels of a volume that are not photo-consistent until none is left to remove; voxel colouring
(Seitz & Dyer, "Photorealistic scene reconstruction by voxel coloring", IJCV 1999) orders the
visits so that occluders are decided before what they hide. Here a sweep visits the slices of
the box along one axis in order; in each slice only the *surface* voxels of the current volume
(an empty 6-neighbour, the outside of the box counting as empty) are tested:

* **visibility** comes from per-view depth (shadow) maps: the minimum camera depth of the
  splatted surface voxels. For a view whose camera lies on the already-swept side of the slice,
  every possible occluder lies in the slices already done in this sweep, so its map is the one
  accumulated slice by slice during the sweep (``D_inc``: each slice is splatted right after it
  was carved). For a camera on the other side the occluders lie in slices not yet visited this
  sweep, unchanged since it began, so the map of the volume at the start of the sweep (``D_start``)
  is exact. With alternating directions, a sweep's ``D_inc`` is the next sweep's ``D_start``.
* **footprint and consistency**: each view that sees the voxel contributes a colour histogram of
  the unoccluded pixels of the voxel's footprint (exposure gains applied) and their mean colour;
  two views agree when their histograms correlate *and* their mean colours differ by at most a
  threshold in every channel (the colour-variance test of voxel colouring, which the histograms'
  coarse bins cannot make on natural textures); the voxel is kept when enough of the views agree
  with each other (:class:`KernelParams`), carved otherwise.

* **skipping what did not change**: a voxel's verdict depends only on which sampled pixels of
  its footprint each view sees (the footprint's place in the image is fixed for a voxel and a
  view, and so are the image and the gains), and a voxel still solid was kept at its last test.
  So each surface voxel first gets a 64-bit *signature*: the views' 64-bit masks of seen
  footprint samples, one after the other, XORed into the state and stirred by three Feistel
  rounds (a bijection of the 64 bits), and the colour test runs only where it differs from the
  one stored at the voxel's last test (a "tested" bit says there is one). Each view's step is
  a bijection of the state, so a change in one view always changes the signature; changes in
  several can cancel, with odds of about 2⁻⁶⁴ per voxel visited. Otherwise the volume is the one
  of testing every voxel; in the late sweeps of a long carve most of the surface is passed over
  (``evaluated_per_sweep`` in the report).

Sweeps repeat until one carves nothing (or ``max_sweeps``). The per-slice kernels are in
:mod:`worker.pipeline.carving.gl` (OpenGL compute) and :mod:`worker.pipeline.carving.kernels_numpy`
(the reference); both implement :class:`CarveBackend`.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.carving.views import CarveView
from worker.pipeline.carving.volume import Grid

MAX_FOOTPRINT = 8
"""A footprint is sampled on at most this many pixels per side (stride sampling beyond)."""

AXES = "xyz"

SIGNATURE_SEEDS = (0x811C9DC5, 0x01000193)
"""Start value of a voxel's 64-bit visibility signature (two 32-bit words; the kernels' ``signature``)."""

SIGNATURE_KEYS = (0x9E3779B9, 0x7F4A7C15, 0xF39CC060)
"""Round keys of the signature's three Feistel rounds."""

SIGNATURE_MIX = (0x7FEB352D, 0x846CA68B)
"""Odd multipliers of the rounds' 32-bit integer mix (x ^= x >> 16; x *= m0; x ^= x >> 15; x *= m1;
x ^= x >> 16)."""

assert MAX_FOOTPRINT == 8, "the signature's footprint masks hold 8 × 8 samples in 64 bits"


@dataclass(frozen=True)
class KernelParams:
    """The numbers the kernels use (from :class:`worker.pipeline.configs.carve.CarveConfig`)."""

    bins: int = 8
    correlation_threshold: float = 0.4
    partner_fraction: float = 0.5
    min_consistent_fraction: float = 0.5
    min_views: int = 2
    min_footprint_pixels: int = 1
    footprint_scale: float = 1.0
    depth_tolerance: float = 1.75
    splat_scale: float = 1.75
    colour_threshold: float = 255.0
    colour_knee: float = 0.0
    """Below this brightness (0–255: the largest channel of the brighter of a pair's footprint
    means) the mean-colour threshold falls linearly with it to ``colour_floor`` at 0 (0: off,
    the same threshold at every brightness)."""
    colour_floor: float = 6.0
    """The threshold at level 0 (0–255 levels; ``CarveConfig.colour_threshold_floor``)."""
    saturation_level: int = 256
    """A footprint pixel's channel is clipped when its byte is at least this (≤ 255; 256: off)."""
    slice_passes: int = 1
    """Passes over each slice in a sweep: after the first, the voxels that the pass's carving
    exposed in the slice are tested at once (1: the paper's sweep, which tests them in the next)."""
    skip_unchanged: bool = True
    """Run the colour test on a surface voxel only when its visibility signature changed since
    its last test (:data:`SIGNATURE_SEEDS`); off: on every surface voxel of every sweep."""

    def float32_colour(self) -> dict[str, np.float32]:
        """The mean-colour test's float32 constants on the 0–1 scale: the threshold at a level
        ``m`` (0–1) is ``min(ctol, cfloor + cslope · m)``, ``ctol`` the ``colour_threshold``,
        ``cfloor`` the ``colour_floor`` and ``cslope = (ctol − cfloor) / knee``; with the
        scaling off (``colour_knee`` 0, or the threshold at 255: histograms only) ``cfloor = ctol``
        and ``cslope = 0``."""
        ctol = np.float32(self.colour_threshold / 255.0)
        if self.colour_knee <= 0.0 or self.colour_floor >= self.colour_threshold or self.colour_threshold >= 255.0:
            return {"ctol": ctol, "cfloor": ctol, "cslope": np.float32(0.0)}
        return {
            "ctol": ctol,
            "cfloor": np.float32(self.colour_floor / 255.0),
            "cslope": np.float32((self.colour_threshold - self.colour_floor) / self.colour_knee),
        }

    def float32(self, grid: Grid) -> dict[str, np.float32]:
        """The float32 constants both backends compute with (so that they agree bit for bit):
        ``dtol`` (depth tolerance, world units), ``kfoot`` / ``ksplat`` (half-side of footprint /
        splat = ``k · f / z``), ``near`` (smallest depth considered), ``halfs`` (half a voxel), the
        thresholds (``ctol``, ``cfloor``, ``cslope``: the mean-colour one's, :meth:`float32_colour`)."""
        s = np.float32(grid.voxel_size)
        return {
            "dtol": np.float32(self.depth_tolerance * grid.voxel_size),
            "kfoot": np.float32(0.5 * self.footprint_scale) * s,
            "ksplat": np.float32(0.5 * self.splat_scale) * s,
            "near": np.float32(0.5) * s,
            "halfs": np.float32(0.5) * s,
            "corr": np.float32(self.correlation_threshold),
            "partner": np.float32(self.partner_fraction),
            "minfrac": np.float32(self.min_consistent_fraction),
            **self.float32_colour(),
        }


@dataclass(frozen=True)
class SliceCounts:
    """What one sweep did in each slice, in visiting order: (N,) int64 arrays."""

    tested: NDArray[np.int64]
    """Surface voxels visited (in every pass over the slice)."""
    evaluated: NDArray[np.int64]
    """Those the colour test ran on (all, or with ``skip_unchanged`` those whose signature changed)."""
    carved: NDArray[np.int64]
    """Voxels carved."""
    passes: NDArray[np.int64]
    """Passes made over the slice (at most ``slice_passes``)."""


class CarveBackend(Protocol):
    """What the sweep needs from a kernel backend (the occupancy lives in the backend)."""

    def render_start_depth(self) -> None:
        """``D_start`` ← the depth maps of the current volume (all surface voxels splatted)."""

    def sweep(self, axis: int, direction: int) -> SliceCounts:
        """One sweep along ``axis`` (+1: increasing index, −1: decreasing); returns what it did
        in each slice; leaves ``D_start`` = this sweep's ``D_inc``."""

    def silhouette_carve(self, views: Sequence[CarveView], masks: NDArray[np.uint8]) -> int:
        """Visual hull: carve every solid voxel whose centre projects inside the image of some
        view but outside its mask (``masks`` (S, H, W) uint8, 0 = background); returns the
        number carved."""

    def occupancy(self) -> NDArray[np.uint8]:
        """(X, Y, Z) uint8 current occupancy (1 = solid)."""

    def solid_count(self) -> int:
        """Number of solid voxels."""


def choose_axis(grid: Grid, views: Sequence[CarveView]) -> int:
    """The box axis most nearly parallel to the viewing directions (largest mean |cosine|
    between the axis and the rays to the box centre), so that few views graze the slices."""
    centre = 0.5 * (grid.box_min + grid.box_max)
    rays = np.array([centre - v.centre for v in views])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return int(np.argmax(np.mean(np.abs(rays), axis=0)))


@dataclass
class SweepLog:
    """What the sweeps did, for the stage report."""

    axis: int
    sweeps: list[dict[str, Any]] = field(default_factory=list)
    converged: bool = False
    stopped_early: bool = False
    """Stopped by ``min_carved_fraction`` (a sweep carved a few voxels), not by a sweep that carved none."""

    def report(self) -> dict[str, Any]:
        return {
            "sweep_axis": AXES[self.axis],
            "sweeps": len(self.sweeps),
            "converged": self.converged,
            "stopped_early": self.stopped_early,
            "carved_per_sweep": [s["carved"] for s in self.sweeps],
            "tested_per_sweep": [s["tested"] for s in self.sweeps],
            "evaluated_per_sweep": [s["evaluated"] for s in self.sweeps],
            "most_slice_passes_per_sweep": [s["most_slice_passes"] for s in self.sweeps],
            "time_per_sweep_s": [s["time_s"] for s in self.sweeps],
            "per_sweep": self.sweeps,
        }


def run_sweeps(
    backend: CarveBackend,
    axis: int,
    max_sweeps: int,
    alternate: bool,
    progress: Callable[[int, int], None] | None = None,
    min_carved_fraction: float = 0.0,
) -> SweepLog:
    """Sweep until a sweep carves nothing — or, ``min_carved_fraction`` > 0, until a round (the
    last sweep, and with ``alternate`` the one before it too, in the other direction) carved
    fewer than that fraction of the solid voxels in each sweep (0: the paper's rule, until the
    volume stops changing) — or ``max_sweeps`` were done. One direction's sweep can carve little
    while the other's still carves much (a visibility front moves one voxel per sweep against
    each), hence both. ``progress(sweep, carved)`` is called after each sweep."""
    log = SweepLog(axis=axis)
    direction = 1
    solid = backend.solid_count() if min_carved_fraction > 0 else 0
    window = 2 if alternate else 1  # the sweeps of a round
    round_low: deque[bool] = deque(maxlen=window)  # whether each carved under the fraction
    for n in range(max_sweeps):
        t0 = time.perf_counter()
        if n == 0 or not alternate:
            backend.render_start_depth()
        counts = backend.sweep(axis, direction)
        n_carved = int(counts.carved.sum())
        entry: dict[str, Any] = {
            "direction": "+" if direction > 0 else "-",
            "tested": int(counts.tested.sum()),
            "evaluated": int(counts.evaluated.sum()),
            "most_slice_passes": int(counts.passes.max(initial=0)),
            "carved": n_carved,
            "time_s": round(time.perf_counter() - t0, 4),
        }
        log.sweeps.append(entry)
        if progress is not None:
            progress(n + 1, n_carved)
        if n_carved == 0:
            log.converged = True
            break
        round_low.append(n_carved < min_carved_fraction * solid)
        if len(round_low) == window and all(round_low):
            log.converged = True
            log.stopped_early = True
            break
        solid -= n_carved
        if alternate:
            direction = -direction
    return log


def slice_order(n: int, direction: int) -> list[int]:
    """Slice indices in visiting order along an axis of ``n`` slices."""
    return list(range(n)) if direction > 0 else list(range(n - 1, -1, -1))


def slice_plane(grid: Grid, axis: int, k: int) -> np.float32:
    """float32 world coordinate of the centres of slice ``k`` along ``axis`` (computed as the
    shaders compute voxel centres: ``origin + k · s`` in float32)."""
    origin = np.float32(grid.box_min[axis] + 0.5 * grid.voxel_size)
    return np.float32(origin + np.float32(k) * np.float32(grid.voxel_size))
