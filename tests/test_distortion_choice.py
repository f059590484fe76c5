"""The radial-distortion rule of the calibration (``sfm/selfcal.py`` :func:`choose_distortion`)
and the score test it starts from (``sfm/bundle.py`` :func:`predicted_decrease`), on synthetic
orbits with known distortion.

* the score test's predicted cost decrease matches what the adjustment with the extra term finds
  (within 20 %, from no distortion to k1 = −0.12 on a 77° lens);
* on distortion-free views the rule rejects k1 by the score test alone: no trial adjustment,
  the reconstruction untouched;
* where k1 is real (−0.05, 8 px at the corners) the trial runs and keeps it, and k2 (absent)
  is rejected by the score test;
* at the rule's boundary (a k1 whose trial gains just over the 2 % RMSE it needs) the score test
  lets the trial run at 0.3, 2 and 4 px of noise: under the Huber loss the score falls to ~0.3
  of the decrease at 4 px, inside :data:`~worker.pipeline.sfm.selfcal.SCORE_MARGIN`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.fixtures import ORBIT_SIZE, centred_start, rising_orbit
from tests.test_bundle import ring_scene, with_noise
from worker.pipeline.sfm import selfcal
from worker.pipeline.sfm.bundle import BundleLayout, BundleOptions, _robust, bundle_adjust, predicted_decrease
from worker.pipeline.sfm.selfcal import choose_distortion

F_ONLY = BundleOptions(refine=frozenset({"f"}), ftol=1e-12, max_nfev=100)
F_K1 = BundleOptions(refine=frozenset({"f", "k1"}), ftol=1e-12, max_nfev=100)


@pytest.mark.parametrize("k1", [0.0, -0.01, -0.03, -0.12])
def test_score_test_predicts_the_decrease_of_a_freed_term(k1: float) -> None:
    """At the optimum with k1 held at 0, the predicted decrease of freeing k1 against the decrease
    the adjustment with k1 free then finds: 0.82–0.97 of it here (the model's curvature is a
    little too high away from the start), and ~1e-6 of the cost without distortion."""
    truth = ring_scene(n_cams=12, n_pts=150, seed=3, params=np.array([800.0, 640.0, 480.0, k1, 0.0]))
    start = dataclasses.replace(with_noise(truth, 0.5), params=np.array([800.0, 640.0, 480.0, 0.0, 0.0]))
    held = bundle_adjust(start, F_ONLY).problem
    cost, predicted = predicted_decrease(held, F_K1)
    freed = bundle_adjust(held, F_K1)
    lay = BundleLayout(freed.problem, F_K1)
    actual = cost - _robust("huber", lay.linearise(lay.x0, jac=False).e, 1.0).cost
    assert freed.problem.params[3] == pytest.approx(k1, abs=1e-3)
    assert 0.75 * actual < predicted < 1.05 * actual, (predicted, actual)
    if k1 == 0.0:
        assert predicted < 1e-5 * cost
    # the start itself unchanged, and nothing freed: nothing to predict
    assert held.params[3] == 0.0
    assert predicted_decrease(held, F_ONLY)[1] < 1e-9 * cost


def test_distortion_free_views_skip_the_trial(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = rising_orbit((0.0, 0.0))
    table = scene.tracks(noise_px=0.3, seed=1)
    recon = centred_start(scene, table)
    trials: list[object] = []
    monkeypatch.setattr(selfcal, "adjust", lambda *a, **k: trials.append(a))
    choice = choose_distortion(table, recon, "auto", *ORBIT_SIZE, frozenset({"f"}), 0)
    assert trials == [], "the trial adjustment ran although the score test rejects k1"
    assert choice.recon is recon and choice.refine == frozenset({"f"})
    assert choice.note.startswith("k1 not tried: the score test predicts"), choice.note


def test_real_distortion_is_tried_and_kept() -> None:
    scene = rising_orbit((0.0, 0.0), k=(-0.05, 0.0))
    table = scene.tracks(noise_px=0.3, seed=1)
    recon = centred_start(scene, table)
    choice = choose_distortion(table, recon, "auto", *ORBIT_SIZE, frozenset({"f"}), 0)
    assert choice.refine == frozenset({"f", "k1"}), choice.note
    assert choice.recon.params[3] == pytest.approx(-0.05, abs=0.003)
    assert choice.recon.params[4] == 0.0
    assert "k1 = -0.0" in choice.note and "kept" in choice.note
    assert "k2 not tried: the score test predicts" in choice.note, choice.note
    assert choice.recon.params[0] == pytest.approx(800.0, rel=0.003)


@pytest.mark.parametrize(("noise_px", "k1"), [(0.3, -0.033), (2.0, -0.21), (4.0, -0.42)])
def test_a_term_at_the_gain_boundary_is_still_tried(noise_px: float, k1: float) -> None:
    scene = rising_orbit((0.0, 0.0), k=(k1, 0.0))
    table = scene.tracks(noise_px=noise_px, seed=1)
    recon = centred_start(scene, table)
    before = float(np.sqrt(np.mean(recon.errors(table, recon.active_obs(table)) ** 2)))
    choice = choose_distortion(table, recon, "auto", *ORBIT_SIZE, frozenset({"f"}), 0)
    assert "k1" in choice.refine, choice.note
    after = float(np.sqrt(np.mean(choice.recon.errors(table, choice.recon.active_obs(table)) ** 2)))
    assert 0.02 <= 1.0 - after / before < 0.03, (before, after)  # the trial keeps it by a hair
    assert choice.recon.params[3] == pytest.approx(k1, abs=0.01)
