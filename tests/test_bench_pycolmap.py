"""Tests of the calibration benchmark's side-by-side pycolmap run (``bench_calibrate --pycolmap``).

* real data (``../shared/datasets``, skipped without it): templeSparseRing through the whole
  bench case — ingest, track, our calibrate, then pycolmap alone on the same 16 images — and
  pycolmap's figures checked against the Middlebury ground truth (the issue's column: 13/16
  registered), its step times against its total, its ratio against ours;
* pycolmap failing (blank frames) is reported in the block, never raised;
* the even frame subset of a long clip, and the machine-speed reference.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from worker.bench_calibrate import (
    CASES,
    PycolmapBench,
    bench_case,
    bench_pycolmap,
    check_bars,
    machine_speed,
    subset_bars,
    subset_note,
)
from worker.pipeline.configs import JobOptions
from worker.pipeline.crosscheck import select_keyframes


def test_temple_sparse_ring_side_by_side(datasets: Path) -> None:
    case = next(c for c in CASES if c.name == "templeSparseRing")
    result = bench_case(datasets, case, None, JobOptions(), PycolmapBench())
    assert result["registered"] == 16, result.get("error")
    py = result["pycolmap"]
    assert (py["frames"], py["frames_total"], py["subset"]) == (16, 16, "all 16 frames")
    assert py["matching"] == "exhaustive" and py["max_features"] == 8192
    # against the ground truth, as ours is evaluated
    assert py["registered"] >= 12, py.get("reason")
    assert py["compared"] == py["registered"]
    assert py["rot_med_deg"] < 2.0
    assert py["centre_med_pct"] < 2.0
    assert abs(py["focal_pct"]) < 5.0
    assert py["mean_px"] < 1.0
    assert set(py["bars_met"]) == set(case.bars)
    # the run's times: three steps, each CPU figure positive, together the whole run's CPU
    assert set(py["timings_s"]) == set(py["timings_cpu_s"]) == {"extract", "match", "map"}
    steps_cpu = sum(py["timings_cpu_s"].values())
    assert all(v > 0 for v in py["timings_cpu_s"].values())
    assert 0.9 * py["calibrate_cpu_s"] <= steps_cpu <= py["calibrate_cpu_s"] + 1e-3
    assert sum(py["timings_s"].values()) <= py["calibrate_s"]
    assert py["speed_ratio"] == pytest.approx(py["calibrate_s"] / result["calibrate_s"], abs=0.01)
    json.dumps(result)  # the block goes into the bench JSON


def test_pycolmap_failure_is_reported(tmp_path: Path) -> None:
    frames = tmp_path / "frames"
    frames.mkdir()
    entries = []
    for k in range(4):
        cv2.imwrite(str(frames / f"f{k}.png"), np.full((480, 640, 3), 128, np.uint8))
        entries.append({"index": k, "file": f"f{k}.png", "name": f"f{k}.png", "frame_number": k + 1})
    index = {"source": "images", "width": 640, "height": 480, "frames": entries}
    (frames / "index.json").write_text(json.dumps(index))
    py = bench_pycolmap(tmp_path, tmp_path / "no-truth-needed", PycolmapBench())
    assert py["registered"] == 0 and py["mean_px"] is None
    assert "no model" in py["reason"] and "rot_med_deg" not in py
    bars = next(c for c in CASES if c.name == "synthetic_stele").bars
    met = check_bars(py, bars)  # does not raise on the missing figures; a failed run meets no accuracy bar
    assert met.pop("max_s") is (py["calibrate_s"] <= bars["max_s"])
    assert met == dict.fromkeys(met, False) and len(met) == len(bars) - 1


def test_long_clip_gets_an_even_subset() -> None:
    frames = [{"index": k, "file": f"frame_{k + 1:05d}.png", "name": f"frame_{k + 1:05d}"} for k in range(240)]
    cfg = PycolmapBench(max_frames=60).config()
    keyframes, _source = select_keyframes(frames, None, cfg)
    assert [kf.index for kf in keyframes] == list(range(0, 240, 4))
    assert subset_note(keyframes, 240) == "60 of 240 frames (one in 4)"
    everything, _source = select_keyframes(frames[:46], None, cfg)
    assert subset_note(everything, 46) == "all 46 frames"


def test_machine_speed_is_quick_and_positive() -> None:
    speed = machine_speed()
    assert all(0 < speed[k] < 30 for k in ("sift_cpu_s", "sift_wall_s", "numpy_cpu_s", "numpy_wall_s"))
    assert len(speed["load_avg"]) == 3


def test_subset_bars_scale_the_registered_count() -> None:
    stele = next(c for c in CASES if c.name == "synthetic_stele").bars
    assert subset_bars(stele, 60, 240) == stele | {"min_registered": 60.0}
    assert subset_bars({"min_registered": 12.0}, 10, 16) == {"min_registered": 8.0}  # 7.5 rounded up
    assert subset_bars(stele, 240, 240) is stele
