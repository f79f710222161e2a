"""Oriolo's fuzzy sonar model (docs/MODEL.md, "One reading") and the fuzzy set algebra on top of it.

Theory of operation
-------------------
One reading of range ``r`` gives every point of the sensor's cone, at distance ``rho`` from the
sensor and angle ``theta`` off its heading, two memberships::

    E_i = f_E(rho, r) * f_r(rho) [* m(theta)]      "empty" evidence
    O_i = f_O(rho, r) * f_r(rho) [* m(theta)]      "occupied" evidence

with f_E = 0 behind the echo (the docs/MODEL.md correction of the paper's typo). A "no echo" reading
(``r`` is NaN) saw nothing up to the sensor's maximum range: ``E_i = f_E(rho, max_range) f_r``
and ``O_i = 0`` everywhere.

Readings are combined with a union (t-conorm). The Dombi union and the algebraic sum are
associative and have an additive generator ``phi``: ``u(a, b) = phi^-1(phi(a) + phi(b))``. So a
map keeps running sums ``t = sum_i phi(mu_i)`` and can also *subtract* a reading that leaves its
window. Plain ``max`` has no such generator ("transformed" values are the memberships themselves,
combined by ``max``); it cannot be undone by subtraction.

From the fused E and O each point gets (complement 1 - mu, intersection min)::

    A = E ∩ O,  I = ¬E ∩ ¬O,  S = E² ∩ ¬O ∩ ¬A ∩ ¬I,  U = ¬S
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wsn_common.config import SensorModelConfig
from wsn_common.errors import ConfigError

# ---- named levels -----------------------------------------------------------------------------
UNIONS = ("dombi", "max", "algebraic_sum")
"""Union names accepted by ``to_transformed`` / ``from_transformed`` (AggregationConfig.union)."""

UNION_CODES = {"dombi": 0, "algebraic_sum": 1, "max": 2}
"""Integer codes of the unions for compiled kernels."""

NO_EVIDENCE = 0.0
"""E and O of a point no reading covers (and the transformed value of no evidence)."""

UNKNOWN_INDETERMINATE = 1.0
"""I of a point without evidence: neither empty nor occupied."""

UNKNOWN_SAFE = 0.0
"""S of a point without evidence: unknown is never safe."""

UNKNOWN_UNSAFE = 1.0
"""U of a point without evidence."""


# ---- one reading ------------------------------------------------------------------------------
def f_empty(rho, r, k_e: float, delta_r: float) -> np.ndarray:
    """Empty membership f_E of points at distance ``rho`` for an echo at range ``r``.

    ``k_e`` for rho < r - delta_r, ``k_e ((r - rho)/delta_r)^2`` for r - delta_r <= rho < r,
    0 for rho >= r. ``rho`` and ``r`` broadcast (metres); returns float64.
    """
    rho = np.asarray(rho, dtype=float)
    r = np.asarray(r, dtype=float)
    q = (r - rho) / delta_r
    return np.where(rho < r - delta_r, k_e, np.where(rho < r, k_e * q * q, 0.0))


def f_occupied(rho, r, k_o: float, delta_r: float) -> np.ndarray:
    """Occupied membership f_O: ``k_o (1 - ((r - rho)/delta_r)^2)`` on r - delta_r <= rho < r + delta_r, else 0.

    ``rho`` and ``r`` broadcast (metres); returns float64.
    """
    rho = np.asarray(rho, dtype=float)
    r = np.asarray(r, dtype=float)
    q = (r - rho) / delta_r
    band = (rho >= r - delta_r) & (rho < r + delta_r)
    return np.where(band, k_o * (1.0 - q * q), 0.0)


def f_radial(rho, d_v: float) -> np.ndarray:
    """Radial modulation ``f_r = 1 - (1 + tanh(2 (rho - d_v)))/2``: confidence falls with distance (metres)."""
    rho = np.asarray(rho, dtype=float)
    return 1.0 - (1.0 + np.tanh(2.0 * (rho - d_v))) / 2.0


def angular_modulation(theta_off, half_aperture) -> np.ndarray:
    """Oriolo's ``m = 1 - (theta/half)^2`` for |theta| <= half, 0 outside (radians, broadcast)."""
    theta = np.abs(np.asarray(theta_off, dtype=float))
    half = np.asarray(half_aperture, dtype=float)
    q = theta / half
    return np.where(theta <= half, 1.0 - q * q, 0.0)


def reading_memberships(rho, theta_off, r: float, model: SensorModelConfig, *,
                        max_range_m: float | None = None,
                        half_aperture_rad: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """E_i and O_i of one reading at points of its cone.

    Parameters
    ----------
    rho, theta_off : array, shape (k,), float64
        Distance from the sensor (metres) and bearing off its heading (radians) of each point.
        The caller passes only points of the cone.
    r : float
        Measured range, metres; NaN means "no echo".
    model : SensorModelConfig
        k_e, k_o, delta_r_m, d_v_m, angular_modulation; ``max_range_m`` and ``aperture_deg``
        unless overridden per sensor by the keyword arguments.

    Returns
    -------
    (E_i, O_i) : two arrays, shape (k,), float64
    """
    rho = np.asarray(rho, dtype=float)
    max_range = model.max_range_m if max_range_m is None else max_range_m
    weight = f_radial(rho, model.d_v_m)
    if model.angular_modulation:
        half = np.deg2rad(model.aperture_deg) / 2 if half_aperture_rad is None else half_aperture_rad
        weight = weight * angular_modulation(theta_off, half)
    if np.isnan(r):
        return f_empty(rho, max_range, model.k_e, model.delta_r_m) * weight, np.zeros_like(rho)
    e = f_empty(rho, r, model.k_e, model.delta_r_m) * weight
    o = f_occupied(rho, r, model.k_o, model.delta_r_m) * weight
    return e, o


# ---- unions -----------------------------------------------------------------------------------
def _check_union(union: str) -> None:
    if union not in UNIONS:
        raise ConfigError(f"unknown union {union!r}; expected one of {UNIONS}")


def to_transformed(mu, union: str, lam: float = 1.0) -> np.ndarray:
    """The union's additive generator phi(mu) (identity for ``max``). ``mu`` in [0, 1)."""
    _check_union(union)
    mu = np.asarray(mu, dtype=float)
    if union == "dombi":
        odds = mu / (1.0 - mu)
        return odds if lam == 1.0 else odds ** lam
    if union == "algebraic_sum":
        return -np.log1p(-mu)
    return mu.copy()


def from_transformed(t, union: str, lam: float = 1.0) -> np.ndarray:
    """Inverse of ``to_transformed``: the membership of a transformed sum ``t`` >= 0."""
    _check_union(union)
    t = np.asarray(t, dtype=float)
    if union == "dombi":
        odds = t if lam == 1.0 else t ** (1.0 / lam)
        return odds / (1.0 + odds)
    if union == "algebraic_sum":
        return -np.expm1(-t)
    return t.copy()


def dombi_union(a, b, lam: float) -> np.ndarray:
    """Dombi t-conorm in closed form: ``1 / (1 + ((1/a - 1)^-lam + (1/b - 1)^-lam)^(-1/lam))``.

    Memberships in [0, 1) broadcast; u(a, 0) = a.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    with np.errstate(divide="ignore", over="ignore"):
        s = (1.0 / a - 1.0) ** (-lam) + (1.0 / b - 1.0) ** (-lam)
        return 1.0 / (1.0 + s ** (-1.0 / lam))


# ---- derived sets -----------------------------------------------------------------------------
@dataclass(frozen=True)
class FuzzySets:
    """The fuzzy sets of a map region; every field has the same shape (e.g. (rows, cols)), float64.

    ``E`` empty, ``O`` occupied, ``A`` ambiguous, ``I`` indeterminate, ``S`` safe, ``U`` unsafe.
    """

    E: np.ndarray
    O: np.ndarray
    A: np.ndarray
    I: np.ndarray
    S: np.ndarray
    U: np.ndarray


def derive_sets(E, O) -> FuzzySets:
    """A, I, S and U from fused E and O (same shape, float64)."""
    E = np.asarray(E, dtype=float)
    O = np.asarray(O, dtype=float)
    A = np.minimum(E, O)
    I = 1.0 - np.maximum(E, O)  # = min(1 - E, 1 - O): 1 - x is monotone in floats too
    S = E * E  # in place from here on: full rasters are large
    tmp = np.subtract(1.0, O)
    np.minimum(S, tmp, out=S)
    np.minimum(S, np.subtract(1.0, A, out=tmp), out=S)
    np.minimum(S, np.subtract(1.0, I, out=tmp), out=S)
    U = np.subtract(1.0, S, out=tmp)
    return FuzzySets(E=E, O=O, A=A, I=I, S=S, U=U)


__all__ = [
    "UNIONS", "UNION_CODES", "NO_EVIDENCE", "UNKNOWN_INDETERMINATE", "UNKNOWN_SAFE", "UNKNOWN_UNSAFE",
    "f_empty", "f_occupied", "f_radial", "angular_modulation", "reading_memberships",
    "to_transformed", "from_transformed", "dombi_union", "FuzzySets", "derive_sets",
]
