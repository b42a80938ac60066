"""TG-43U1 dose against hand-computed and published values; DVH metrics with known answers."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from needleplan.dosimetry import (
    MODEL_6711,
    CylinderY,
    DoseGrid,
    Ellipsoid,
    cumulative_dvh,
    dose_on_grid,
    dose_rate,
    geometry_factor_line,
    implant_metrics,
    total_dose_Gy,
)
from needleplan.dosimetry.dvh import dose_covering_fraction, dose_covering_volume

L = 0.30  # cm, active length of the 6711
LAM = 0.965  # cGy / (h U), TG-43U1 Table I


def g_line_by_hand(along_cm, rho_cm):
    """beta / (L rho), beta from the two end points (independent of the package)."""
    beta = math.atan((along_cm + L / 2) / rho_cm) - math.atan((along_cm - L / 2) / rho_cm)
    return beta / (L * rho_cm)


G0 = 2 * math.atan(L / 2) / L  # G_L(1 cm, 90 deg)


def rate_at(away_cm, along_cm, sk=1.0, formalism="line"):
    """Dose rate of one seed at the origin, axis +y, at (away, along) cm."""
    p = np.array([[10 * away_cm, 10 * along_cm, 0.0]])
    return float(dose_rate(p, [[0.0, 0.0, 0.0]], sk, formalism=formalism)[0])


def test_line_source_at_reference_point_is_lambda_times_strength():
    for sk in (0.3, 0.5, 1.7):
        assert rate_at(1.0, 0.0, sk) == pytest.approx(LAM * sk, rel=1e-12)
    # the reference point in any direction perpendicular to the axis
    p = np.array([[0.0, 0.0, 10.0], [-7.0710678118654755, 0.0, 7.0710678118654755]])
    np.testing.assert_allclose(dose_rate(p, [[0, 0, 0]], 0.5), LAM * 0.5, rtol=1e-12)


def test_line_source_hand_computed_points():
    # transverse axis at 2 cm: G ratio x g_L(2) = 0.814, F = 1
    g2 = 2 * math.atan(L / 4) / (L * 2)
    assert rate_at(2.0, 0.0) == pytest.approx(LAM * g2 / G0 * 0.814, rel=1e-12)
    # on the axis at 2 cm: G = 1 / (r^2 - L^2 / 4), F(2, 0) = 0.442
    assert rate_at(0.0, 2.0) == pytest.approx(LAM / (4 - L**2 / 4) / G0 * 0.814 * 0.442, rel=1e-12)
    # (away 1, along 1): r = sqrt 2, theta = 45; g_L and F interpolated linearly by hand
    r = math.sqrt(2)
    g = 1.0 + (r - 1.0) / 0.5 * (0.908 - 1.0)
    f1, f2 = (0.925 + 0.972) / 2, (0.926 + 0.970) / 2
    F = f1 + (r - 1.0) * (f2 - f1)
    assert rate_at(1.0, 1.0) == pytest.approx(LAM * g_line_by_hand(1.0, 1.0) / G0 * g * F, rel=1e-9)


@pytest.mark.parametrize(
    ("away", "along", "published"),
    # TG-43U1 along-away dose-rate table of the 6711 (cGy / (h U)), consensus values
    [
        (2.0, 0.0, 0.197),
        (3.0, 0.0, 0.0682),
        (1.0, 1.0, 0.427),
        (0.0, 1.0, 0.368),
        (2.0, 2.0, 0.0764),
        (0.0, 2.0, 0.0879),
        (1.0, 0.5, 0.754),
    ],
)
def test_line_source_matches_published_along_away_table(away, along, published):
    assert rate_at(away, along) == pytest.approx(published, rel=0.01)
    # the seed is symmetric about its transverse plane
    assert rate_at(away, -along) == pytest.approx(rate_at(away, along), rel=1e-12)


def test_point_source_at_one_cm_and_far_field():
    assert rate_at(1.0, 0.0, 0.5, "point") == pytest.approx(LAM * 0.5 * 0.944, rel=1e-12)
    # 1D: no angular dependence
    assert rate_at(0.0, 3.0, formalism="point") == pytest.approx(
        rate_at(3.0, 0.0, formalism="point"), rel=1e-12
    )
    # far away the line-source geometry factor is the inverse square law
    assert geometry_factor_line(10.0, 37.0, L) * 100 == pytest.approx(1.0, abs=1e-3)


def test_dose_is_invariant_under_rotation_and_additive_over_seeds(rng):
    seeds = rng.uniform(0, 30, (5, 3))
    axes = rng.normal(size=(5, 3))
    pts = rng.uniform(-5, 35, (40, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    a = dose_rate(pts, seeds, 0.4, axes=axes)
    b = dose_rate(pts @ q.T, seeds @ q.T, 0.4, axes=axes @ q.T)
    np.testing.assert_allclose(a, b, rtol=1e-10)
    parts = sum(dose_rate(pts, seeds[i], 0.4, axes=axes[i]) for i in range(5))
    np.testing.assert_allclose(a, parts, rtol=1e-12)
    assert np.all(np.isfinite(dose_rate(seeds, seeds, 0.4, axes=axes)))  # at the seeds too


def test_total_dose_is_initial_rate_times_mean_life():
    tau_h = 59.4 * 24 / math.log(2)
    assert MODEL_6711.mean_life_h == pytest.approx(tau_h, rel=1e-14)
    assert float(total_dose_Gy(7.0)) == pytest.approx(7.0 * tau_h / 100, rel=1e-14)
    # independent: integrate the decaying dose rate to infinity
    t_half_h = 59.4 * 24
    integral, _ = quad(lambda t: 7.0 * 2 ** (-t / t_half_h), 0, np.inf)
    assert float(total_dose_Gy(7.0)) == pytest.approx(integral / 100, rel=1e-8)


def test_dose_on_grid_equals_pointwise_dose():
    grid = DoseGrid.covering([0, 0, 0], [10, 8, 6], 2.0)
    assert grid.shape == (5, 4, 3) and grid.origin_mm == (1.0, 1.0, 1.0)
    seeds = np.array([[3.3, 4.1, 2.2], [7.0, 1.0, 5.0]])
    d = dose_on_grid(grid, seeds, 0.5, chunk_points=7)
    x, y, z = grid.axes()
    expect = total_dose_Gy(dose_rate([[x[4], y[1], z[2]]], seeds, 0.5))
    assert d[4, 1, 2] == pytest.approx(float(expect[0]), rel=1e-12)


def test_dvh_metrics_on_a_synthetic_field_with_known_answers(rng):
    # 100 prostate voxels with doses 1..100 Gy (shuffled), 1 mm^3 each
    pro = rng.permutation(np.arange(1, 101, dtype=float))
    assert dose_covering_fraction(pro, 0.90) == 11.0  # hottest 90 voxels: 11..100
    assert dose_covering_fraction(pro, 0.10) == 91.0
    # rectum: 3000 voxels 0..2999 Gy, hottest 2 cc = 2000 voxels -> 1000 Gy
    rec = rng.permutation(np.arange(3000, dtype=float))
    assert dose_covering_volume(rec, 2000.0, 1.0) == 1000.0
    assert dose_covering_volume(rec, 2000.0, 8.0) == 2750.0  # 250 voxels of 8 mm^3: 2999..2750
    assert dose_covering_volume(rec[:1999], 2000.0, 1.0) is None  # smaller than 2 cc
    dose = np.concatenate([pro, rec, np.full(10, 5.0)])
    masks = np.zeros((3, dose.size), bool)
    masks[0, :100], masks[1, 100:3100], masks[2, 3100:] = True, True, True
    m = implant_metrics(dose, 50.0, 1.0, masks[0], urethra=masks[2], rectum=masks[1])
    assert m == {
        "D90_Gy": 11.0,
        "V100_pct": 51.0,
        "V150_pct": 26.0,
        "urethra_D10_Gy": 5.0,
        "rectum_D2cc_Gy": 1000.0,
    }
    m = implant_metrics(dose, 50.0, 1.0, masks[0])
    assert m["urethra_D10_Gy"] is None and m["rectum_D2cc_Gy"] is None
    np.testing.assert_allclose(cumulative_dvh(pro, [0, 11, 50.5, 101]), [100, 90, 50, 0])


def test_structures():
    e = Ellipsoid((45, 25, 30), (25, 22, 20))
    grid = DoseGrid.covering([0, 0, 0], [90, 70, 60], 1.0)
    n = e.contains(grid.points()).sum()
    assert n == pytest.approx(e.volume_mm3, rel=0.01)
    c = CylinderY((45, 4), 6.0, (5, 45), box_lo=(0, 0, 0), box_hi=(90, 70, 60))
    inside = c.contains([[45, 20, 0.5], [45, 20, -0.5], [45, 4, 5], [50.9, 30, 4], [45, 46, 4]])
    assert inside.tolist() == [True, False, False, True, False]
