"""Transparency of the delayed master/slave impedance teleoperator, thesis Sec. 4.5.

Frequency responses (4.33)-(4.37) of the two-port (4.18)-(4.21) with the
force-feedback filter 1 / (1 + s tau)^2 of (4.27) (``params.tau = 0``: none):

* transmitted impedance ``Z_t = F_h / x_m'`` (4.33), with its limits in free motion
  ``Z_t0 = Z_m`` (4.34) and against a rigid environment ``Z_t,inf`` (4.35);
* force fidelity ``K_t = F_h / F_e`` (4.36) and its rigid limit (4.37).

The rational parts are evaluated as polynomial ratios at s = jw (what
``scipy.signal.freqs`` does; the tests cross-check against it, but importing
``scipy.signal`` costs seconds, too much for a start-up check); the delays multiply
them as ``exp(-j w d)``. Impedances are in [N s/m], frequencies in [rad/s]; the
environment ``Z_e = F_e / x_s'`` is any complex response (a spring-damper from
:func:`spring_damper_impedance`, say).

Note on (4.36)-(4.37): eliminating x_s' from (4.18)-(4.19) with F_e = Z_e x_s' gives
``x_s' = k_p Z_s e^{-s d1} x_m' / (Z_s + Z_e)``, hence

    K_t = k_f e^{-s d2} / (1 + s tau)^2 + Z_m (Z_s + Z_e) e^{s d1} / (k_p Z_s Z_e).

The printed (4.36)-(4.37) carry ``e^{s (d1 + d2)}`` on the second term and no
filter on the first; that is inconsistent with (4.33) (it does not satisfy
``K_t = Z_t x_m' / F_e``), so the derived form is used. Its magnitude on the
imaginary axis depends on the delays only through d1 + d2.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from teleop.common.analysis.llewellyn import (
    ImpedanceParams,
    _check_value,
    _omega,
    _split_delay,
)
from teleop.common.errors import AnalysisError

__all__ = [
    "master_impedance",
    "slave_impedance",
    "force_filter",
    "spring_damper_impedance",
    "transmitted_impedance",
    "transmitted_impedance_free",
    "transmitted_impedance_rigid",
    "force_fidelity",
    "force_fidelity_rigid",
]

Complex = NDArray[np.complex128]


def _freqs(num: list[float], den: list[float], w: NDArray[np.float64]) -> Complex:
    """num(jw) / den(jw), coefficients highest power first (as ``scipy.signal.freqs``)."""
    s = 1j * w
    return np.asarray(np.polyval(num, s) / np.polyval(den, s), dtype=complex)


def master_impedance(params: ImpedanceParams, omega: ArrayLike) -> Complex:
    """Z_m(jw) = M_m jw + D_m + K_m / (jw) [N s/m]. Shape (n,)."""
    w = _omega(omega)
    return _freqs([params.Mm, params.Dm, params.Km], [1.0, 0.0], w)


def slave_impedance(params: ImpedanceParams, omega: ArrayLike) -> Complex:
    """Z_s(jw) = M_s jw + D_s + K_s / (jw) [N s/m]. Shape (n,)."""
    w = _omega(omega)
    return _freqs([params.Ms, params.Ds, params.Ks], [1.0, 0.0], w)


def force_filter(params: ImpedanceParams, omega: ArrayLike) -> Complex:
    """Force-feedback filter 1 / (1 + jw tau)^2 of (4.27) [-]; 1 when tau = 0. Shape (n,)."""
    w = _omega(omega)
    t = params.tau
    if t == 0.0:
        return np.ones(w.shape, dtype=complex)
    return _freqs([1.0], [t * t, 2.0 * t, 1.0], w)


def spring_damper_impedance(Ke: float, De: float, omega: ArrayLike) -> Complex:
    """Environment Z_e(jw) = D_e + K_e / (jw) of a spring-damper [N s/m]. Shape (n,).

    Args:
        Ke: stiffness [N/m], >= 0.
        De: damping [N s/m], >= 0 (not both zero).
        omega: frequencies [rad/s], > 0. Shape (n,).
    """
    k = _check_value("Ke", Ke, "environment stiffness", "N/m", allow_zero=True)
    d = _check_value("De", De, "environment damping", "N s/m", allow_zero=True)
    if k == 0.0 and d == 0.0:
        raise AnalysisError("Ke", "spring-damper with Ke = De = 0 is free motion; use Z_e = 0")
    w = _omega(omega)
    return _freqs([d, k], [1.0, 0.0], w)


def _environment(environment: ArrayLike | complex, w: NDArray[np.float64]) -> Complex:
    ze = np.broadcast_to(np.asarray(environment, dtype=complex), w.shape)
    if not np.all(np.isfinite(ze)):
        raise AnalysisError("environment", "Z_e must be finite; use the *_rigid functions")
    return ze


def transmitted_impedance(
    params: ImpedanceParams,
    omega: ArrayLike,
    environment: ArrayLike | complex,
    round_trip_delay: float,
) -> Complex:
    """Transmitted impedance Z_t(jw) of (4.33) [N s/m].

    ``Z_t = Z_m + k_p k_f Z_s Z_e e^{-s d_rt} / ((Z_s + Z_e)(1 + s tau)^2)``.

    Args:
        params: impedances, scalings and filter tau.
        omega: frequencies [rad/s], > 0. Shape (n,).
        environment: Z_e(jw) [N s/m], finite; scalar or shape (n,); 0 is free motion.
        round_trip_delay: d_rt = d1 + d2 [s], >= 0.

    Returns:
        Z_t(jw). Shape (n,).
    """
    w = _omega(omega)
    d1, d2 = _split_delay(round_trip_delay, None)
    ze = _environment(environment, w)
    zm, zs = master_impedance(params, w), slave_impedance(params, w)
    delay = np.exp(-1j * w * (d1 + d2))
    return zm + params.kpkf * zs * ze * delay * force_filter(params, w) / (zs + ze)


def transmitted_impedance_free(params: ImpedanceParams, omega: ArrayLike) -> Complex:
    """Free-motion limit Z_t0 = Z_m of (4.34) [N s/m]. Shape (n,)."""
    return master_impedance(params, omega)


def transmitted_impedance_rigid(
    params: ImpedanceParams, omega: ArrayLike, round_trip_delay: float
) -> Complex:
    """Rigid-environment limit Z_t,inf of (4.35) [N s/m]. Shape (n,).

    ``Z_t,inf = Z_m + k_p k_f Z_s e^{-s d_rt} / (1 + s tau)^2``.
    """
    w = _omega(omega)
    d1, d2 = _split_delay(round_trip_delay, None)
    delay = np.exp(-1j * w * (d1 + d2))
    return master_impedance(params, w) + params.kpkf * slave_impedance(params, w) * delay * force_filter(
        params, w
    )


def force_fidelity(
    params: ImpedanceParams,
    omega: ArrayLike,
    environment: ArrayLike | complex,
    round_trip_delay: float,
    *,
    forward_delay: float | None = None,
) -> Complex:
    """Force fidelity K_t(jw) = F_h / F_e, (4.36) as derived in the module note [-].

    ``K_t = k_f e^{-s d2} / (1 + s tau)^2 + Z_m (Z_s + Z_e) e^{s d1} / (k_p Z_s Z_e)``;
    ideally ``K_t ~ k_f``.

    Args:
        params: impedances, scalings and filter tau.
        omega: frequencies [rad/s], > 0. Shape (n,).
        environment: Z_e(jw) [N s/m], finite and non-zero; scalar or shape (n,).
        round_trip_delay: d_rt = d1 + d2 [s], >= 0.
        forward_delay: d1 [s]; default d_rt / 2.

    Returns:
        K_t(jw). Shape (n,).
    """
    w = _omega(omega)
    d1, d2 = _split_delay(round_trip_delay, forward_delay)
    ze = _environment(environment, w)
    if np.any(ze == 0):
        raise AnalysisError("environment", "K_t = F_h / F_e is undefined in free motion (Z_e = 0)")
    zm, zs = master_impedance(params, w), slave_impedance(params, w)
    s = 1j * w
    return (params.kf * np.exp(-s * d2) * force_filter(params, w)
            + zm * (zs + ze) * np.exp(s * d1) / (params.kp * zs * ze))


def force_fidelity_rigid(
    params: ImpedanceParams,
    omega: ArrayLike,
    round_trip_delay: float,
    *,
    forward_delay: float | None = None,
) -> Complex:
    """Rigid-environment limit of K_t, (4.37) as derived in the module note [-]. Shape (n,).

    ``K_t,inf = k_f e^{-s d2} / (1 + s tau)^2 + Z_m e^{s d1} / (k_p Z_s)``.
    """
    w = _omega(omega)
    d1, d2 = _split_delay(round_trip_delay, forward_delay)
    s = 1j * w
    return (params.kf * np.exp(-s * d2) * force_filter(params, w)
            + master_impedance(params, w) * np.exp(s * d1) / (params.kp * slave_impedance(params, w)))
