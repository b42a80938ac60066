"""AAPM TG-43 (TG-43U1) dose calculation for low-energy brachytherapy seeds.

Source of the formalism and of the consensus data: M. J. Rivard, B. M. Coursey, L. A. DeWerd,
W. F. Hanson, M. S. Huq, G. S. Ibbott, M. G. Mitch, R. Nath, J. F. Williamson, *Update of AAPM
Task Group No. 43 Report: A revised AAPM protocol for brachytherapy dose calculations*,
Med. Phys. 31(3), 633-674 (2004) ("TG-43U1"): eqs. (1), (4), (11) and, for the model 6711
I-125 seed (Oncura / GE Healthcare / Amersham "OncoSeed" 6711), the consensus dose-rate
constant (Table I), the line-source radial dose function g_L(r) (Table III), the 2D anisotropy
function F(r, theta) (Table VIII) and the 1D anisotropy function phi_an(r) (Table VIII).

Units: TG-43 works in cm; this module takes mm at its interface (like the rest of needleplan)
and converts. Air-kerma strength S_K in U (1 U = 1 uGy m^2 / h = 1 cGy cm^2 / h), dose rates in
cGy/h, total doses in Gy.

Formalism (TG-43U1):

- line source (2D), eq. (1): D(r, theta) = S_K Lambda [G_L(r, theta) / G_L(r0, theta0)]
  g_L(r) F(r, theta), with r0 = 1 cm, theta0 = 90 deg and the line-source geometry factor
  G_L(r, theta) = beta / (L r sin theta) (beta: the angle the active length L subtends at the
  point), G_L = 1 / (r^2 - L^2 / 4) on the axis;
- point source (1D), eq. (11): D(r) = S_K Lambda [G_L(r, theta0) / G_L(r0, theta0)] g_L(r)
  phi_an(r) (the form TG-43U1 recommends, with the line-source geometry on the transverse axis);
- permanent implant: the dose rate decays as exp(-t / tau) with the mean life
  tau = t_half / ln 2, so the total dose is the initial dose rate times tau.

Interpolation and extrapolation ([choice], following TG-43U1 section IV.B): g_L linear in r
between the tabulated points, its value at 0.1 cm below 0.1 cm and log-linear beyond 10 cm;
F(r, theta) bilinear in (r, theta), with the nearest tabulated r outside 0.5-5 cm and theta
folded onto 0-90 deg (the seed is symmetric); phi_an(r) linear, nearest outside the table.
Points on the active length itself (closer than ``RHO_MIN_CM`` to the axis) are evaluated at
``RHO_MIN_CM`` from it, which keeps the geometry factor finite there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

R0_CM = 1.0  #: TG-43 reference distance
RHO_MIN_CM = 0.05  #: [choice] distance floor from the source axis inside the active length


@dataclass(frozen=True, eq=False)
class SeedModel:
    """Consensus TG-43 data of one seed model.

    Attributes
    ----------
    name : str
    dose_rate_constant : Lambda, cGy / (h U)
    active_length_cm : L of the line-source geometry factor, cm
    half_life_days : radionuclide half-life, days
    radial_r_cm, radial_g : (a,) tabulated g_L(r)
    anisotropy_r_cm : (b,) radii of F(r, theta) and phi_an(r), cm
    anisotropy_theta_deg : (c,) polar angles of F, deg (0..90)
    anisotropy_F : (c, b) F(r, theta), rows theta, columns r
    anisotropy_phi : (b,) phi_an(r)
    reference : citation of the data
    """

    name: str
    dose_rate_constant: float
    active_length_cm: float
    half_life_days: float
    radial_r_cm: Array
    radial_g: Array
    anisotropy_r_cm: Array
    anisotropy_theta_deg: Array
    anisotropy_F: Array
    anisotropy_phi: Array
    reference: str

    @property
    def mean_life_h(self) -> float:
        """Mean life tau = t_half / ln 2, hours."""
        return self.half_life_days * 24.0 / np.log(2.0)

    def g_L(self, r_cm: ArrayLike) -> Array:
        """Line-source radial dose function g_L(r) (dimensionless), r in cm."""
        r = np.asarray(r_cm, dtype=np.float64)
        rt, gt = self.radial_r_cm, self.radial_g
        g = np.interp(r, rt, gt)  # constant below the first point
        far = r > rt[-1]
        if np.any(far):
            slope = np.log(gt[-1] / gt[-2]) / (rt[-1] - rt[-2])
            g = np.where(far, gt[-1] * np.exp(slope * (r - rt[-1])), g)
        return g

    def F(self, r_cm: ArrayLike, theta_deg: ArrayLike) -> Array:
        """2D anisotropy function F(r, theta), bilinear; theta folded onto 0..90 deg."""
        r = np.clip(np.asarray(r_cm, np.float64), self.anisotropy_r_cm[0], self.anisotropy_r_cm[-1])
        th = np.asarray(theta_deg, np.float64) % 360.0
        th = np.where(th > 180.0, 360.0 - th, th)
        th = np.where(th > 90.0, 180.0 - th, th)
        rt, tt, ft = self.anisotropy_r_cm, self.anisotropy_theta_deg, self.anisotropy_F
        i = np.clip(np.searchsorted(rt, r, side="right") - 1, 0, rt.size - 2)
        j = np.clip(np.searchsorted(tt, th, side="right") - 1, 0, tt.size - 2)
        a = (r - rt[i]) / (rt[i + 1] - rt[i])
        b = (th - tt[j]) / (tt[j + 1] - tt[j])
        return (
            (1 - a) * (1 - b) * ft[j, i]
            + a * (1 - b) * ft[j, i + 1]
            + (1 - a) * b * ft[j + 1, i]
            + a * b * ft[j + 1, i + 1]
        )

    def phi_an(self, r_cm: ArrayLike) -> Array:
        """1D anisotropy function phi_an(r), linear, nearest outside the table."""
        return np.interp(np.asarray(r_cm, np.float64), self.anisotropy_r_cm, self.anisotropy_phi)


def _with_90(theta: list[float], table: list[list[float]], n_r: int) -> tuple[Array, Array]:
    """Append the theta = 90 deg row, F = 1 by definition."""
    return np.array([*theta, 90.0]), np.array([*table, [1.0] * n_r])


_T6711, _F6711 = _with_90(
    [0, 5, 10, 20, 30, 40, 50, 60, 70, 80],
    [
        [0.333, 0.370, 0.442, 0.488, 0.520, 0.550],
        [0.400, 0.429, 0.497, 0.535, 0.561, 0.587],
        [0.519, 0.537, 0.580, 0.609, 0.630, 0.645],
        [0.716, 0.705, 0.727, 0.743, 0.752, 0.760],
        [0.846, 0.834, 0.842, 0.846, 0.848, 0.852],
        [0.926, 0.925, 0.926, 0.926, 0.928, 0.928],
        [0.972, 0.972, 0.970, 0.969, 0.969, 0.969],
        [0.991, 0.991, 0.987, 0.987, 0.987, 0.987],
        [0.996, 0.996, 0.996, 0.995, 0.995, 0.995],
        [1.000, 1.000, 1.000, 0.999, 0.999, 0.999],
    ],
    6,
)

#: Model 6711 I-125 (Oncura/Amersham OncoSeed), TG-43U1 consensus data.
MODEL_6711 = SeedModel(
    name="6711",
    dose_rate_constant=0.965,
    active_length_cm=0.30,
    half_life_days=59.4,
    radial_r_cm=np.array(
        [0.10, 0.15, 0.25, 0.50, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0]
    ),
    radial_g=np.array(
        [
            1.055,
            1.078,
            1.082,
            1.071,
            1.042,
            1.000,
            0.908,
            0.814,
            0.632,
            0.496,
            0.364,
            0.270,
            0.199,
            0.148,
            0.109,
            0.0803,
        ]
    ),
    anisotropy_r_cm=np.array([0.5, 1.0, 2.0, 3.0, 4.0, 5.0]),
    anisotropy_theta_deg=_T6711,
    anisotropy_F=_F6711,
    anisotropy_phi=np.array([0.973, 0.944, 0.941, 0.942, 0.943, 0.944]),
    reference="Rivard et al., Med. Phys. 31(3), 633-674 (2004), TG-43U1 Tables I, III, VIII",
)

SEED_MODELS: dict[str, SeedModel] = {"6711": MODEL_6711}


def seed_model(name: str) -> SeedModel:
    """The seed model of a name ("6711"); ValueError naming the known ones otherwise."""
    try:
        return SEED_MODELS[name]
    except KeyError:
        raise ValueError(f"unknown seed model {name!r}; known: {sorted(SEED_MODELS)}") from None


def geometry_factor_line(r_cm: ArrayLike, theta_deg: ArrayLike, length_cm: float) -> Array:
    """Line-source geometry factor G_L(r, theta), cm^-2 (TG-43U1 eq. 4).

    Parameters
    ----------
    r_cm : (...) distance from the source centre, cm
    theta_deg : (...) polar angle from the source axis, deg
    length_cm : active length L, cm
    """
    r = np.asarray(r_cm, np.float64)
    th = np.radians(np.asarray(theta_deg, np.float64))
    along = r * np.cos(th)
    rho = np.abs(r * np.sin(th))
    half = 0.5 * length_cm
    on_source = np.abs(along) <= half
    rho = np.where(on_source, np.maximum(rho, RHO_MIN_CM), rho)
    # beta: angle subtended by the segment [-L/2, L/2] at (along, rho)
    beta = np.arctan2(along + half, rho) - np.arctan2(along - half, rho)
    with np.errstate(divide="ignore", invalid="ignore"):
        off_axis = beta / (length_cm * rho)
        on_axis = 1.0 / (along**2 - half**2)
    return np.where(rho > 1e-9, off_axis, on_axis)


def _polar(points_mm: Array, centres_mm: Array, axes: Array) -> tuple[Array, Array]:
    """Distance (p, s) cm and polar angle (p, s) deg of points about each seed's axis."""
    d = (points_mm[:, None, :] - centres_mm[None, :, :]) / 10.0  # cm
    r = np.linalg.norm(d, axis=2)
    along = np.einsum("psk,sk->ps", d, axes)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(r > 0, along / r, 0.0)
    theta = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return r, theta


def dose_rate(
    points_mm: ArrayLike,
    seeds_mm: ArrayLike,
    strength_U: ArrayLike,
    model: SeedModel = MODEL_6711,
    axes: ArrayLike | None = None,
    formalism: str = "line",
) -> Array:
    """Initial dose rate (p,) cGy/h at points, summed over seeds (TG-43U1 eqs. 1 and 11).

    Parameters
    ----------
    points_mm : (p, 3) mm, dose points
    seeds_mm : (s, 3) mm, seed centres
    strength_U : scalar or (s,), air-kerma strength of each seed, U
    model : SeedModel
    axes : (s, 3) or (3,), seed axis directions (normalized here); default the y axis
    formalism : "line" (2D, F(r, theta)) or "point" (1D, phi_an(r))
    """
    p = np.asarray(points_mm, np.float64).reshape(-1, 3)
    s = np.asarray(seeds_mm, np.float64).reshape(-1, 3)
    sk = np.broadcast_to(np.asarray(strength_U, np.float64), (s.shape[0],))
    ax = np.broadcast_to(
        np.asarray([0.0, 1.0, 0.0] if axes is None else axes, np.float64), s.shape
    ).copy()
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    L = model.active_length_cm
    g0 = geometry_factor_line(R0_CM, 90.0, L)
    r, theta = _polar(p, s, ax)
    if formalism == "line":
        shape = geometry_factor_line(r, theta, L) / g0 * model.F(r, theta)
    elif formalism == "point":
        shape = geometry_factor_line(r, 90.0, L) / g0 * model.phi_an(r)
    else:
        raise ValueError(f"formalism must be 'line' or 'point', got {formalism!r}")
    return model.dose_rate_constant * (shape * model.g_L(r)) @ sk


def total_dose_Gy(initial_rate_cGy_h: ArrayLike, model: SeedModel = MODEL_6711) -> Array:
    """Total dose (Gy) of a permanent implant: initial rate (cGy/h) times the mean life (h)."""
    return np.asarray(initial_rate_cGy_h, np.float64) * model.mean_life_h / 100.0
