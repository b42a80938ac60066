"""Constitutive laws against finite differences and closed forms."""

import numpy as np
import pytest

from needleplan.errors import ElementInversionError
from needleplan.fem import LinearElastic, NeoHookean, table1_preset
from needleplan.fem.materials import (
    lame_from_young_poisson,
    material_tangent,
    neo_hookean_energy,
    second_piola_kirchhoff,
    young_poisson_from_lame,
)

LAM, MU = 0.98, 0.0201  # prostate, MPa


def random_F(rng, n, amplitude=0.3):
    F = np.eye(3) + amplitude * rng.standard_normal((n, 3, 3))
    F[np.linalg.det(F) < 0.2] = np.eye(3)
    return F


def C_of(F):
    return F.swapaxes(-1, -2) @ F


def S_of_C(C, lam, mu):
    """PK2 as a function of C alone (J = sqrt(det C)), written independently of the package."""
    Ci = np.linalg.inv(C)
    J = np.sqrt(np.linalg.det(C))
    return mu * (np.eye(3) - Ci) + lam * J * (J - 1) * Ci


def test_pk2_is_twice_energy_derivative_wrt_C(rng):
    for F in random_F(rng, 5):
        S = second_piola_kirchhoff(F, LAM, MU)
        # S = 2 dW/dC is equivalent to P = F S = dW/dF, which is cheap to difference.
        P_fd = np.zeros((3, 3))
        h = 1e-6
        for i in range(3):
            for j in range(3):
                dF = np.zeros((3, 3))
                dF[i, j] = h
                P_fd[i, j] = (
                    neo_hookean_energy(F + dF, LAM, MU) - neo_hookean_energy(F - dF, LAM, MU)
                ) / (2 * h)
        np.testing.assert_allclose(F @ S, P_fd, rtol=1e-6, atol=1e-9)


def test_material_tangent_is_derivative_of_pk2(rng):
    for F in random_F(rng, 4):
        C = C_of(F)
        D = material_tangent(F, LAM, MU)
        h = 1e-6
        for k in range(3):
            for l in range(3):
                dC = np.zeros((3, 3))
                dC[k, l] += h
                dC[l, k] += h  # dE_kl = h (symmetric), dC = 2 dE
                fd = (S_of_C(C + dC, LAM, MU) - S_of_C(C - dC, LAM, MU)) / (2 * h)
                np.testing.assert_allclose(D[:, :, k, l], fd, rtol=2e-5, atol=1e-8)


def test_material_tangent_at_identity_is_lame():
    D = material_tangent(np.eye(3), LAM, MU)
    eye = np.eye(3)
    lame = LAM * np.einsum("ij,kl->ijkl", eye, eye) + MU * (
        np.einsum("ik,jl->ijkl", eye, eye) + np.einsum("il,jk->ijkl", eye, eye)
    )
    np.testing.assert_allclose(D, lame, atol=1e-14)


@pytest.mark.parametrize("material", [NeoHookean(lam=LAM, mu=MU), LinearElastic(lam=LAM, mu=MU)])
def test_element_tangent_is_derivative_of_element_force(rng, material):
    m = 6
    F = random_F(rng, m, 0.2)
    G = rng.standard_normal((m, 4, 3))
    G[:, 0] = -G[:, 1:].sum(axis=1)  # gradients of a partition of unity sum to zero
    lam = np.full(m, LAM)
    mu = np.full(m, MU)
    f, K = material.element_kernels(F, G, lam, mu, want_tangent=True)
    h = 1e-7
    for b in range(4):
        for k in range(3):
            dF = h * G[:, b]  # du_bk = h changes F_kJ by h G_bJ
            Fp, Fm = F.copy(), F.copy()
            Fp[:, k, :] += dF
            Fm[:, k, :] -= dF
            fp, _ = material.element_kernels(Fp, G, lam, mu, want_tangent=False)
            fm, _ = material.element_kernels(Fm, G, lam, mu, want_tangent=False)
            np.testing.assert_allclose(K[:, :, :, b, k], (fp - fm) / (2 * h), rtol=1e-5, atol=1e-10)


def test_element_force_is_energy_gradient(rng):
    mat = NeoHookean(lam=LAM, mu=MU)
    m = 4
    F = random_F(rng, m, 0.2)
    lam, mu = np.full(m, LAM), np.full(m, MU)
    G = rng.standard_normal((m, 4, 3))
    G[:, 0] = -G[:, 1:].sum(axis=1)
    f, _ = mat.element_kernels(F, G, lam, mu, want_tangent=False)
    h = 1e-6
    for a in range(4):
        for i in range(3):
            Fp, Fm = F.copy(), F.copy()
            Fp[:, i, :] += h * G[:, a]
            Fm[:, i, :] -= h * G[:, a]
            fd = (mat.energy_density(Fp, lam, mu) - mat.energy_density(Fm, lam, mu)) / (2 * h)
            np.testing.assert_allclose(f[:, a, i], fd, rtol=1e-6, atol=1e-10)


def test_cauchy_stress_matches_push_forward_of_pk2(rng):
    mat = NeoHookean(lam=LAM, mu=MU)
    F = random_F(rng, 5)
    lam, mu = np.full(5, LAM), np.full(5, MU)
    S = second_piola_kirchhoff(F, LAM, MU)
    J = np.linalg.det(F)
    expected = F @ S @ F.swapaxes(1, 2) / J[:, None, None]
    np.testing.assert_allclose(mat.cauchy_stress(F, lam, mu), expected, rtol=1e-12, atol=1e-14)


def test_uniaxial_closed_form_of_physics_notes():
    # Prostate at stretch 0.8 with free lateral faces: t = 1.11522196, P11 = -15168.465 Pa.
    lam, mu, l = 9.8e5, 2.01e4, 0.8
    s = np.roots([lam * l**2, mu - lam * l, -mu]).max()
    t = np.sqrt(s)
    assert t == pytest.approx(1.11522196, abs=1e-8)
    F = np.diag([l, t, t])[None]
    P = NeoHookean(lam=lam, mu=mu).first_piola_kirchhoff(F, np.array([lam]), np.array([mu]))[0]
    assert P[0, 0] == pytest.approx(-15168.465, abs=1e-3)
    assert abs(P[1, 1]) < 1e-6 * mu and abs(P[2, 2]) < 1e-6 * mu


def test_inverted_deformation_is_reported():
    F = np.diag([1.0, 1.0, -0.5])[None]
    with pytest.raises(ElementInversionError):
        neo_hookean_energy(F, LAM, MU)
    with pytest.raises(ElementInversionError):
        NeoHookean(lam=LAM, mu=MU).element_kernels(
            F, np.zeros((1, 4, 3)), np.ones(1), np.ones(1), True
        )


def test_rigid_rotation_gives_zero_stress():
    th = 1.1
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    sigma = NeoHookean(lam=LAM, mu=MU).cauchy_stress(R[None], np.array([LAM]), np.array([MU]))
    assert np.abs(sigma).max() < 1e-15
    # The linear model is not rotation invariant: it reports a spurious stress.
    lin = LinearElastic(lam=LAM, mu=MU).cauchy_stress(R[None], np.array([LAM]), np.array([MU]))
    assert np.abs(lin).max() > 0.1 * LAM


def test_parameter_conversions_round_trip():
    lam, mu = lame_from_young_poisson(60e3, 0.49)
    E, nu = young_poisson_from_lame(lam, mu)
    assert E == pytest.approx(60e3) and nu == pytest.approx(0.49)
    preset = table1_preset()
    assert preset["prostate"]["lam"] == pytest.approx(0.98)
    assert preset["surrounding"]["mu"] == pytest.approx(0.0067)
    E, nu = young_poisson_from_lame(preset["prostate"]["lam"], preset["prostate"]["mu"])
    assert E == pytest.approx(0.0599, rel=1e-2) and nu == pytest.approx(0.49, abs=1e-3)


def test_invalid_parameters_rejected():
    with pytest.raises(ValueError, match="mu"):
        NeoHookean(lam=1.0, mu=-1.0)
    with pytest.raises(ValueError, match="elements"):
        NeoHookean(lam=np.ones(3), mu=1.0).parameters(4)
