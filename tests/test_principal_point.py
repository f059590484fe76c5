"""The principal-point rule of the calibration (``sfm/selfcal.py`` :func:`choose_principal_point`)
and the covariance it rests on (``sfm/bundle.py`` :func:`intrinsics_covariance`), on synthetic
orbits with a known principal point.

* an off-centre principal point on a wide-angle orbit is determined and recovered;
* a principal point exactly at the centre is kept there (the χ² test does not reject it);
* on a near-orthographic orbit (the Middlebury dino's geometry) an off-centre principal point is
  not determined, and the rule keeps the centre instead of letting it drift;
* the covariance matches the spread of the estimates over noise draws (Monte Carlo).
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.fixtures import ORBIT_SIZE as SIZE
from tests.fixtures import centred_start
from tests.fixtures import rising_orbit as orbit
from worker.pipeline.sfm.adjust import adjust, intrinsics_uncertainty
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.selfcal import choose_principal_point

CENTRE = np.array([(SIZE[0] - 1) / 2.0, (SIZE[1] - 1) / 2.0])


def test_off_centre_principal_point_is_recovered() -> None:
    scene = orbit((40.0, -30.0))
    table = scene.tracks(noise_px=0.3, seed=1)
    recon = centred_start(scene, table)
    biased = float(np.hypot(*(recon.params[1:3] - scene.params[1:3])))
    choice = choose_principal_point(table, recon, "auto", *SIZE, frozenset({"f"}), 0)
    assert "pp" in choice.refine, choice.note
    assert choice.note.startswith("refined"), choice.note
    assert choice.sd_px is not None and max(choice.sd_px) < 2.0
    error = float(np.hypot(*(choice.recon.params[1:3] - scene.params[1:3])))
    assert biased == pytest.approx(50.0, abs=0.5)
    assert error < 2.0, (choice.recon.params, scene.params)
    assert abs(choice.recon.params[0] / scene.params[0] - 1.0) < 0.005


def test_centred_principal_point_stays_fixed() -> None:
    scene = orbit((0.0, 0.0))
    table = scene.tracks(noise_px=0.3, seed=1)
    recon = centred_start(scene, table)
    choice = choose_principal_point(table, recon, "auto", *SIZE, frozenset({"f"}), 0)
    assert choice.refine == frozenset({"f"}), choice.note
    assert "the centre fits" in choice.note
    assert choice.recon is recon
    np.testing.assert_array_equal(choice.recon.params[1:3], CENTRE)


def test_near_orthographic_orbit_keeps_the_centre() -> None:
    # 10× the focal length and the distance: the same image, but a 6° field of view (dino: 7°)
    scene = orbit((40.0, -30.0), focal=8000.0, radius=60.0)
    table = scene.tracks(noise_px=0.3, seed=1)
    recon = centred_start(scene, table)
    choice = choose_principal_point(table, recon, "auto", *SIZE, frozenset({"f"}), 0)
    assert choice.refine == frozenset({"f"}), choice.note
    assert "do not determine" in choice.note
    assert choice.sd_px is not None and max(choice.sd_px) > 0.005 * np.hypot(*SIZE)
    forced = choose_principal_point(table, recon, True, *SIZE, frozenset({"f"}), 0)
    assert "pp" in forced.refine
    off = choose_principal_point(table, recon, False, *SIZE, frozenset({"f"}), 0)
    assert off.recon is recon and off.refine == frozenset({"f"})


def test_covariance_matches_the_spread_over_noise() -> None:
    """The errors of f, cx, cy over 8 noise draws, divided by their σ from the normal equations,
    have a mean square near 1 (χ² with 24 degrees of freedom: 0.5–1.6 at 95 %; a σ off by 2× in
    either direction gives 0.25 or 4)."""
    scene = orbit((40.0, -30.0))
    refine = frozenset({"f", "pp"})
    z2 = []
    for seed in range(8):
        table = scene.tracks(noise_px=0.5, seed=100 + seed)
        recon = Reconstruction.empty(table, scene.params)
        for f in range(scene.n_frames):
            recon.set_pose(f, scene.R[f], scene.t[f])
        recon.points[:] = scene.points
        recon.has_point[:] = True
        adjust(table, recon, None, refine=refine, fixed_frames=[0], max_nfev=30)
        cov = intrinsics_uncertainty(table, recon, refine, [0])
        assert cov is not None and cov.names == ("f", "cx", "cy")
        assert cov.sigma_px == pytest.approx(0.5, rel=0.1)
        sd = np.array([cov.sd("f"), cov.sd("cx"), cov.sd("cy")])
        z2.extend(((recon.params[:3] - scene.params[:3]) / sd) ** 2)
    assert 0.4 < float(np.mean(z2)) < 2.0, z2
