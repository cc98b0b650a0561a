"""Llewellyn absolute stability of the delayed master/slave impedance two-port.

Thesis Sec. 4.4 (eqs. (4.18)-(4.30)). With the MPSMC enforcing the desired
impedances (4.5) and (4.10), the teleoperator seen from the operator and the
environment is the two-port

    [F_h, -x_s']^T = H(s) [x_m', F_e]^T                                  (4.20)

    H = [[Z_m,                  k_f e^{-s d2} / (1 + s tau)^2],
         [-k_p e^{-s d1},       1 / Z_s                      ]]          (4.21), (4.27)

with Z_m = M_m s + D_m + K_m / s, Z_s = M_s s + D_s + K_s / s, forward delay d1,
backward delay d2 and round-trip delay d_rt = d1 + d2. ``tau = 0`` is the
unfiltered scheme of (4.21). The analysis is scalar (one Cartesian axis of the
diagonal impedance matrices), as in the thesis.

Everything here is pure computation on numpy arrays: no I/O, no plotting. The
optimisation (4.31) lives in :mod:`teleop.common.analysis.llewellyn_tuning`, the
transparency functions (4.32)-(4.37) in :mod:`teleop.common.analysis.transparency`.

Notes on the thesis text (it came from a PDF):
    * Llewellyn's third condition is printed as
      ``2Re(h11)Re(h22) - Re(h12 h21) - |Re(h12 h21)| >= 0``. The standard
      criterion, and the only one that yields (4.22), uses ``|h12 h21|``, the
      modulus of the product (with ``|Re(.)|`` the delay term would read
      ``k_p k_f (cos - |cos|)`` instead of ``k_p k_f (cos - 1)``). We use
      ``|h12 h21|``; :func:`llewellyn_from_hybrid` and the closed forms agree
      to rounding (tested).
    * (4.28) is implemented as printed; it equals the compact form
      ``first + k_p k_f / (1 + w^2 tau^2) (cos(d_rt w + 2 atan(w tau)) - 1)``
      because ``e^{-j w d} / (1 + j w tau)^2`` has modulus ``1 / (1 + w^2 tau^2)``
      and phase ``-(d w + 2 atan(w tau))``.
    * (4.26) only names ``w_0 = f(...)``; the closed form is the largest root of
      the biquadratic of (4.25), derived in :func:`crossing_frequency`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from teleop.common.errors import AnalysisError

__all__ = [
    "ImpedanceParams",
    "ConditionResult",
    "StabilityCertificate",
    "hybrid_matrix",
    "llewellyn_from_hybrid",
    "llewellyn_lambda",
    "lower_envelope",
    "filtered_lower_envelope",
    "critical_stiffness",
    "critical_filter_constant",
    "crossing_frequency",
    "tail_frequency",
    "frequency_grid",
    "certificate",
    "check_params",
    "FilterSearch",
    "minimum_filter_constant",
]

#: Relative tolerance of the inequality tests tau >= tau_c (4.30): the tuning sets
#: tau = tau_c exactly (4.31f), which must not fail on rounding.
REL_TOL = 1e-9

#: Lambda is accepted as non-negative down to ``-LAMBDA_ATOL * k_p * k_f``
#: (Lambda(0) = 0 exactly, so rounding near the origin must not fail the check).
LAMBDA_ATOL = 1e-9


def _check_value(name: str, value: Any, what: str, unit: str, *, allow_zero: bool) -> float:
    if isinstance(value, (bool, str, bytes)):
        raise AnalysisError(name, f"{what} must be a number [{unit}], got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise AnalysisError(name, f"{what} must be a number [{unit}], got {value!r}") from None
    if not math.isfinite(x):
        raise AnalysisError(name, f"{what} must be finite [{unit}], got {x!r}")
    if allow_zero and x < 0.0:
        raise AnalysisError(name, f"{what} must be >= 0 [{unit}], got {x!r}")
    if not allow_zero and x <= 0.0:
        raise AnalysisError(name, f"{what} must be > 0 [{unit}], got {x!r}")
    return x


def _check_delay(round_trip_delay: Any) -> float:
    return _check_value(
        "round_trip_delay", round_trip_delay, "round-trip delay", "s", allow_zero=True
    )


#: field -> (description, unit, zero allowed)
_FIELDS: dict[str, tuple[str, str, bool]] = {
    "Mm": ("master mass", "kg", False),
    "Dm": ("master damping", "N s/m", False),
    "Km": ("master stiffness", "N/m", True),
    "Ms": ("slave mass", "kg", False),
    "Ds": ("slave damping", "N s/m", False),
    "Ks": ("slave stiffness", "N/m", True),
    "kp": ("position scaling k_p", "-", False),
    "kf": ("force scaling k_f", "-", False),
    "tau": ("force-feedback filter constant", "s", True),
}


@dataclass(frozen=True)
class ImpedanceParams:
    """Desired master and slave impedances, scalings and force filter (one axis).

    Attributes:
        Mm: master mass M_m of (4.5) [kg], > 0.
        Dm: master damping D_m of (4.5) [N s/m], > 0.
        Km: master stiffness K_m of (4.5) [N/m], >= 0.
        Ms: slave mass M_s of (4.10) [kg], > 0.
        Ds: slave damping D_s of (4.10) [N s/m], > 0.
        Ks: slave stiffness K_s of (4.10) [N/m], >= 0.
        kp: position scaling k_p of (4.10) [-], > 0.
        kf: force scaling k_f of (4.5) [-], > 0.
        tau: time constant of the second-order force-feedback filter
            1 / (1 + s tau)^2 of (4.27) [s], >= 0; 0 means no filter.

    Raises:
        AnalysisError: naming the first field that is not finite or out of range.
    """

    Mm: float
    Dm: float
    Km: float
    Ms: float
    Ds: float
    Ks: float
    kp: float = 1.0
    kf: float = 1.0
    tau: float = 0.0

    def __post_init__(self) -> None:
        for name, (what, unit, allow_zero) in _FIELDS.items():
            value = _check_value(name, getattr(self, name), what, unit, allow_zero=allow_zero)
            object.__setattr__(self, name, value)

    @classmethod
    def from_mapping(cls, values: dict[str, Any], *, prefix: str = "") -> ImpedanceParams:
        """Build from a mapping with the field names as keys (e.g. a TOML table).

        Args:
            values: mapping with keys ``Mm, Dm, Ms, Ds, Ks`` (required) and
                ``Km`` (default 0), ``kp``, ``kf`` (default 1), ``tau`` (default 0).
                Other keys are ignored.
            prefix: prepended to the key in error messages (``"stations."``).

        Raises:
            AnalysisError: a required key is missing or a value is invalid.
        """
        defaults = {"Km": 0.0, "kp": 1.0, "kf": 1.0, "tau": 0.0}
        kwargs: dict[str, Any] = {}
        for name in _FIELDS:
            if name in values:
                kwargs[name] = values[name]
            elif name in defaults:
                kwargs[name] = defaults[name]
            else:
                raise AnalysisError(prefix + name, f"missing ({_FIELDS[name][0]} [{_FIELDS[name][1]}])")
        try:
            return cls(**kwargs)
        except AnalysisError as exc:
            raise AnalysisError(prefix + exc.parameter, str(exc).split(": ", 1)[1]) from None

    def replace(self, **changes: float) -> ImpedanceParams:
        """Copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def scaled_slave(self, factor: float) -> ImpedanceParams:
        """Copy with M_s, D_s, K_s multiplied by ``factor`` (Sec. 4.7, Fig. 4.3)."""
        return self.replace(Ms=self.Ms * factor, Ds=self.Ds * factor, Ks=self.Ks * factor)

    def as_dict(self) -> dict[str, float]:
        """Field name -> value, in declaration order."""
        return dataclasses.asdict(self)

    @property
    def kpkf(self) -> float:
        """Loop scaling k_p k_f [-]."""
        return self.kp * self.kf


# --------------------------------------------------------------------------- H(jw)


def _omega(omega: ArrayLike) -> NDArray[np.float64]:
    w = np.asarray(omega, dtype=float)
    if np.any(w <= 0) or not np.all(np.isfinite(w)):
        raise AnalysisError("omega", "frequencies must be finite and > 0 [rad/s]")
    return w


def _split_delay(round_trip_delay: float, forward_delay: float | None) -> tuple[float, float]:
    d = _check_delay(round_trip_delay)
    d1 = 0.5 * d if forward_delay is None else _check_value(
        "forward_delay", forward_delay, "forward delay", "s", allow_zero=True
    )
    if d1 > d:
        raise AnalysisError("forward_delay", f"forward delay {d1} s exceeds the round trip {d} s")
    return d1, d - d1


def hybrid_matrix(
    params: ImpedanceParams,
    omega: ArrayLike,
    round_trip_delay: float,
    *,
    forward_delay: float | None = None,
    filtered: bool = True,
) -> NDArray[np.complex128]:
    """Hybrid matrix H(jw) of the delayed two-port, (4.21) with the filter (4.27).

    Args:
        params: impedances and scalings; ``params.tau`` is the filter constant.
        omega: frequencies [rad/s], > 0. Shape (n,).
        round_trip_delay: d_rt = d1 + d2 [s], >= 0.
        forward_delay: master-to-slave delay d1 [s]; default d_rt / 2. Only the
            round trip enters Lambda.
        filtered: apply the force-feedback filter 1 / (1 + s tau)^2 to h12 (4.27).

    Returns:
        H(jw). Shape (n, 2, 2), complex.
    """
    w = _omega(omega)
    d1, d2 = _split_delay(round_trip_delay, forward_delay)
    p = params
    s = 1j * w
    H = np.empty(w.shape + (2, 2), dtype=complex)
    H[..., 0, 0] = p.Mm * s + p.Dm + p.Km / s
    h12 = p.kf * np.exp(-s * d2)
    if filtered and p.tau > 0.0:
        h12 = h12 / (1.0 + s * p.tau) ** 2
    H[..., 0, 1] = h12
    H[..., 1, 0] = -p.kp * np.exp(-s * d1)
    H[..., 1, 1] = 1.0 / (p.Ms * s + p.Ds + p.Ks / s)
    return H


def llewellyn_from_hybrid(
    H: NDArray[np.complexfloating],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Llewellyn's frequency-domain conditions from the entries of H(jw).

    Args:
        H: hybrid matrices. Shape (n, 2, 2).

    Returns:
        ``(Re h11, Re h22, Lambda)``, each shape (n,), with
        ``Lambda = 2 Re(h11) Re(h22) - Re(h12 h21) - |h12 h21|`` (the thesis's
        un-normalised form, whose closed form is (4.22)/(4.28)).
    """
    h11, h12, h21, h22 = H[..., 0, 0], H[..., 0, 1], H[..., 1, 0], H[..., 1, 1]
    prod = h12 * h21
    lam = 2.0 * h11.real * h22.real - prod.real - np.abs(prod)
    return h11.real, h22.real, lam


# ------------------------------------------------------------- closed forms (4.22)+


def _slave_term(p: ImpedanceParams, w: NDArray[np.float64]) -> NDArray[np.float64]:
    """First term of (4.22): 2 D_m Re(1/Z_s(jw)) [-]."""
    w2 = w * w
    return 2.0 * p.Dm * p.Ds * w2 / (p.Ds**2 * w2 + (p.Ms * w2 - p.Ks) ** 2)


def llewellyn_lambda(
    params: ImpedanceParams,
    omega: ArrayLike,
    round_trip_delay: float,
    *,
    filtered: bool = True,
) -> NDArray[np.float64]:
    """Lambda(w) in closed form: (4.28) with the filter, (4.22) without.

    ``Lambda(w) >= 0`` for all w is Llewellyn's third condition; ``Re(h11) = D_m``
    and the pole conditions hold for any positive parameters.

    Args:
        params: impedances and scalings; ``params.tau`` is the filter constant.
        omega: frequencies [rad/s], > 0. Shape (n,).
        round_trip_delay: d_rt [s], >= 0.
        filtered: use (4.28) with ``params.tau``; False (or tau = 0) gives (4.22).

    Returns:
        Lambda(w) [-]. Shape (n,).
    """
    w = _omega(omega)
    d = _check_delay(round_trip_delay)
    p = params
    first = _slave_term(p, w)
    x = d * w
    # cos(x) - 1 written as -2 sin^2(x/2): same value, no cancellation near w = 0.
    cos_m1 = -2.0 * np.sin(0.5 * x) ** 2
    tau = p.tau if filtered else 0.0
    if tau == 0.0:
        return first + p.kpkf * cos_m1  # (4.22)
    wt = w * tau
    q = 1.0 + wt * wt
    # (4.28): k_p k_f / q * (((1 - w^2 tau^2) cos(x) - 2 w tau sin(x)) / q - 1); the
    # numerator minus q is rearranged as (1 - w^2 tau^2)(cos x - 1) - 2 w tau (w tau + sin x).
    bracket = ((1.0 - wt * wt) * cos_m1 - 2.0 * wt * (wt + np.sin(x))) / q
    return first + p.kpkf / q * bracket


def lower_envelope(params: ImpedanceParams, omega: ArrayLike) -> NDArray[np.float64]:
    """Lower envelope of the unfiltered Lambda, (4.25): the delay term at its minimum.

    Args:
        params: impedances and scalings (tau is ignored).
        omega: frequencies [rad/s], > 0. Shape (n,).

    Returns:
        ``2 D_m D_s w^2 / (D_s^2 w^2 + (M_s w^2 - K_s)^2) - 2 k_p k_f``. Shape (n,).
    """
    w = _omega(omega)
    return _slave_term(params, w) - 2.0 * params.kpkf


def filtered_lower_envelope(params: ImpedanceParams, omega: ArrayLike) -> NDArray[np.float64]:
    """Lower envelope of the filtered Lambda (4.28) (the argument behind (4.30)).

    The delay term of (4.28) is ``k_p k_f / (1 + w^2 tau^2) (cos(phi) - 1)``, so its
    minimum over the delay is ``-2 k_p k_f / (1 + w^2 tau^2)``; Lambda touches this
    envelope wherever cos(phi) = -1, i.e. infinitely often as w grows.

    Args:
        params: impedances, scalings and ``tau``.
        omega: frequencies [rad/s], > 0. Shape (n,).

    Returns:
        The envelope [-]. Shape (n,).
    """
    w = _omega(omega)
    return _slave_term(params, w) - 2.0 * params.kpkf / (1.0 + (w * params.tau) ** 2)


def critical_stiffness(
    params: ImpedanceParams, round_trip_delay: float, *, tau: float | None = None
) -> float:
    """Low-frequency slave-stiffness bound K_c (4.24) or K_c,tau (4.29) [N/m].

    From d^2 Lambda / d w^2 at w = 0: ``4 D_m D_s / K_s^2 - k_p k_f (2 tau + d_rt)^2``
    (4.23), positive iff ``K_s < 2 sqrt(D_m D_s / (k_p k_f)) / (2 tau + d_rt)``.

    Args:
        params: impedances and scalings.
        round_trip_delay: worst-case d_rt [s], >= 0.
        tau: filter constant [s]; default ``params.tau``; 0 gives K_c of (4.24).

    Returns:
        The bound [N/m]; ``inf`` when ``2 tau + d_rt = 0``.
    """
    d = _check_delay(round_trip_delay)
    t = params.tau if tau is None else _check_value("tau", tau, "filter constant", "s", allow_zero=True)
    if 2.0 * t + d == 0.0:
        return math.inf
    return float(_critical_stiffness(params.Dm, params.Ds, params.kpkf, t, d))


def _critical_stiffness(Dm: Any, Ds: Any, k: Any, tau: Any, d: float) -> Any:
    """K_c,tau (4.29) on floats or arrays; ``2 tau + d`` must be > 0."""
    return 2.0 * np.sqrt(Dm * Ds / k) / (2.0 * tau + d)


def critical_filter_constant(params: ImpedanceParams) -> float:
    """Smallest filter constant tau_c of (4.30) [s]: ``M_s sqrt(k_p k_f / (D_m D_s))``.

    At high frequency the slave term of (4.28) decays like ``2 D_m D_s / (M_s^2 w^2)``
    and the filtered delay envelope like ``2 k_p k_f / (tau^2 w^2)``; tau >= tau_c
    makes the first decay no faster than the second.
    """
    p = params
    return float(_critical_filter_constant(p.Dm, p.Ms, p.Ds, p.kpkf))


def _critical_filter_constant(Dm: Any, Ms: Any, Ds: Any, k: Any) -> Any:
    """tau_c (4.30) on floats or arrays."""
    return Ms * np.sqrt(k / (Dm * Ds))


def crossing_frequency(params: ImpedanceParams) -> float:
    """High-frequency zero crossing w_0 of the lower envelope (4.25), i.e. (4.26) [rad/s].

    With x = w^2 and k = k_p k_f, (4.25) = 0 is the biquadratic

        k M_s^2 x^2 - B x + k K_s^2 = 0,   B = D_m D_s + 2 k M_s K_s - k D_s^2,

    whose discriminant factors as ``(D_m D_s - k D_s^2)(D_m D_s + 4 k M_s K_s - k D_s^2)``.
    Real positive roots exist iff ``D_m >= k D_s`` (the envelope's peak, ``2 D_m / D_s
    - 2 k`` at ``w = sqrt(K_s / M_s)``, is then >= 0); w_0 is the larger one:

        w_0^2 = (B + sqrt(disc)) / (2 k M_s^2).

    Returns:
        w_0 [rad/s]; 0.0 when ``D_m < k_p k_f D_s`` (the envelope is negative at every
        frequency, so there is no frequency band below which Lambda >= 0 is guaranteed).
    """
    p = params
    return float(_crossing_frequency(p.Dm, p.Ms, p.Ds, p.Ks, p.kpkf))


def _crossing_frequency(Dm: Any, Ms: Any, Ds: Any, Ks: Any, k: Any) -> Any:
    """w_0 (4.26) on floats or arrays (0 where D_m < k D_s)."""
    Dm, Ms, Ds, Ks = (np.asarray(v, dtype=float) for v in (Dm, Ms, Ds, Ks))
    gap = Dm - k * Ds
    B = Dm * Ds + 2.0 * k * Ms * Ks - k * Ds**2
    disc = (Ds * gap) * (Dm * Ds + 4.0 * k * Ms * Ks - k * Ds**2)
    x = (B + np.sqrt(np.maximum(disc, 0.0))) / (2.0 * k * Ms**2)
    return np.where(gap < 0.0, 0.0, np.sqrt(np.maximum(x, 0.0)))


def tail_frequency(params: ImpedanceParams, round_trip_delay: float) -> float:
    """Frequency above which the filtered Lambda (4.28) is provably non-negative [rad/s].

    Lambda >= :func:`filtered_lower_envelope`, and the envelope >= 0 iff, with
    x = w^2 and k = k_p k_f,

        a x^2 + b x + c >= 0,  a = D_m D_s tau^2 - k M_s^2,
                               b = D_m D_s - k D_s^2 + 2 k M_s K_s,  c = -k K_s^2.

    ``a >= 0`` is exactly (4.30); at tau = tau_c (a = 0) the sign is decided by b.
    Together with a grid up to beyond this frequency, this certifies Lambda >= 0
    at all frequencies above the grid's lower end.

    Args:
        params: impedances, scalings and tau.
        round_trip_delay: d_rt [s]; with d_rt = 0 and tau = 0, Lambda is the slave
            term alone and the tail frequency is 0.

    Returns:
        The frequency [rad/s]; ``inf`` if the envelope is negative at arbitrarily high
        frequencies (tau < tau_c, or a = 0 and b <= 0), so that Lambda < 0 somewhere
        above any bound.
    """
    d = _check_delay(round_trip_delay)
    p = params
    if d == 0.0 and p.tau == 0.0:
        return 0.0
    k = p.kpkf
    P = p.Dm * p.Ds
    a = P * p.tau**2 - k * p.Ms**2
    b = P - k * p.Ds**2 + 2.0 * k * p.Ms * p.Ks
    c = -k * p.Ks**2
    if abs(a) <= REL_TOL * k * p.Ms**2:
        a = 0.0
    if a < 0.0:
        return math.inf
    if a == 0.0:
        if b > 0.0:
            return math.sqrt(-c / b)
        return 0.0 if (b == 0.0 and c == 0.0) else math.inf
    sq = math.sqrt(b * b - 4.0 * a * c)
    x = -2.0 * c / (b + sq) if b > 0.0 else (-b + sq) / (2.0 * a)
    return math.sqrt(max(x, 0.0))


# ---------------------------------------------------------------------- the grid


def _characteristic_frequencies(p: ImpedanceParams, d: float) -> list[float]:
    freqs = [p.Ds / p.Ms]
    if p.Ks > 0.0:
        freqs.append(math.sqrt(p.Ks / p.Ms))
        freqs.append(p.Ks / p.Ds)
    if p.tau > 0.0:
        freqs.append(1.0 / p.tau)
    if d + 2.0 * p.tau > 0.0:
        freqs.append(2.0 * math.pi / (d + 2.0 * p.tau))
    w0 = crossing_frequency(p)
    if w0 > 0.0:
        freqs.append(w0)
    return freqs


def frequency_grid(
    params: ImpedanceParams,
    round_trip_delay: float,
    *,
    points_per_period: int = 40,
    points_per_decade: int = 200,
    omega_min: float | None = None,
    omega_max: float | None = None,
    max_points: int = 2_000_000,
) -> NDArray[np.float64]:
    """Log + linear frequency grid resolving the delay oscillation of Lambda.

    The phase of the delay term of (4.28) is ``d_rt w + 2 atan(w tau)``; its slope is
    at most ``d_rt + 2 tau``, so one oscillation spans at least
    ``2 pi / (d_rt + 2 tau)`` rad/s. The linear part samples that with
    ``points_per_period`` points; the log part resolves the low-frequency end.

    Args:
        params: impedances, scalings and tau.
        round_trip_delay: d_rt [s], >= 0.
        points_per_period: linear samples per delay oscillation period.
        points_per_decade: log samples per decade.
        omega_min: lowest frequency [rad/s]; default 1e-3 times the lowest
            characteristic frequency (slave poles and zero, 1/tau, 2 pi/(d_rt+2 tau), w_0).
        omega_max: highest frequency [rad/s]; default 50 times the highest
            characteristic frequency, and at least 2 times :func:`tail_frequency`
            when that is finite.
        max_points: refuse grids larger than this.

    Returns:
        Sorted unique frequencies [rad/s]. Shape (n,).

    Raises:
        AnalysisError: the grid would exceed ``max_points`` (``"round_trip_delay"``).
    """
    d = _check_delay(round_trip_delay)
    p = params
    chars = _characteristic_frequencies(p, d)
    lo = omega_min if omega_min is not None else 1e-3 * min(chars)
    hi = omega_max if omega_max is not None else 50.0 * max(chars)
    if omega_max is None:
        tail = tail_frequency(p, d)
        if math.isfinite(tail):
            hi = max(hi, 2.0 * tail)
    if not (0.0 < lo < hi and math.isfinite(hi)):
        raise AnalysisError("omega", f"bad grid bounds [{lo}, {hi}] rad/s")
    n_log = max(int(points_per_decade * math.log10(hi / lo)), 2)
    parts = [np.geomspace(lo, hi, n_log)]
    span = d + 2.0 * p.tau
    if span > 0.0:
        step = 2.0 * math.pi / (span * points_per_period)
        n_lin = int(hi / step)
        if n_lin + n_log > max_points:
            raise AnalysisError(
                "round_trip_delay",
                f"a {d} s round trip needs {n_lin + n_log} grid points up to {hi:.4g} rad/s "
                f"(limit {max_points}); pass omega_max or a coarser points_per_period",
            )
        lin = np.arange(1, n_lin + 1) * step
        parts.append(lin[lin > lo])
    return np.unique(np.concatenate(parts))


# -------------------------------------------------------------------- certificate


@dataclass(frozen=True)
class ConditionResult:
    """Outcome of one stability condition.

    Attributes:
        name: ``"poles"``, ``"imaginary_poles"``, ``"re_h11"``, ``"re_h22"``,
            ``"lambda"``, ``"stiffness"`` (4.29) or ``"filter"`` (4.30).
        equation: the thesis equation(s) it comes from.
        ok: whether it holds.
        value: the measured quantity (min over the grid, K_s, tau ...).
        limit: what it is compared with (0, K_c,tau, tau_c ...).
        message: one line for humans; for a failure it says by how much.
    """

    name: str
    equation: str
    ok: bool
    value: float
    limit: float
    message: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "ok", bool(self.ok))
        object.__setattr__(self, "value", float(self.value))
        object.__setattr__(self, "limit", float(self.limit))


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class StabilityCertificate:
    """Llewellyn absolute-stability certificate of one tuning for one worst-case delay.

    ``ok`` means: the pole conditions hold, ``Re h11, Re h22 >= 0`` and ``Lambda >= 0``
    (with the params' filter) on the grid, ``K_s < margin K_c,tau`` (4.29),
    ``tau >= tau_c`` (4.30), and Lambda is provably >= 0 above ``omega_tail``,
    which the grid covers.

    Attributes:
        params: the tuning checked.
        round_trip_delay: worst-case d_rt [s].
        conditions: every condition evaluated, in a fixed order.
        lambda_min: min of Lambda (4.28) with ``params.tau`` on the grid [-].
        omega_at_lambda_min: where that min is [rad/s].
        lambda_min_unfiltered: min of Lambda (4.22) (no filter) on the grid [-].
        omega_at_lambda_min_unfiltered: where that min is [rad/s].
        omega_first_negative: lowest grid frequency with Lambda (4.28) < 0
            [rad/s]; nan if none.
        omega_first_negative_unfiltered: same for (4.22) [rad/s]; nan if none.
        K_c: unfiltered stiffness bound (4.24) [N/m].
        K_c_tau: filtered stiffness bound (4.29) with ``params.tau`` [N/m].
        stiffness_ratio: ``K_s / K_c,tau`` [-] (must be < ``margin``).
        margin: the factor applied to K_c,tau for the "much less than" [-].
        tau_c: critical filter constant (4.30) [s].
        tau_ratio: ``tau / tau_c`` [-] (must be >= 1).
        omega_0: crossing frequency (4.26) of the unfiltered envelope [rad/s].
        omega_tail: above it Lambda (4.28) >= 0 analytically (inf: never) [rad/s].
        omega_min: grid lower end [rad/s].
        omega_max: grid upper end [rad/s].
        n_points: grid size.
    """

    params: ImpedanceParams
    round_trip_delay: float
    conditions: tuple[ConditionResult, ...]
    lambda_min: float
    omega_at_lambda_min: float
    lambda_min_unfiltered: float
    omega_at_lambda_min_unfiltered: float
    omega_first_negative: float
    omega_first_negative_unfiltered: float
    K_c: float
    K_c_tau: float
    stiffness_ratio: float
    margin: float
    tau_c: float
    tau_ratio: float
    omega_0: float
    omega_tail: float
    omega_min: float
    omega_max: float
    n_points: int

    @property
    def ok(self) -> bool:
        """True when every condition holds."""
        return all(c.ok for c in self.conditions)

    @property
    def failures(self) -> tuple[ConditionResult, ...]:
        """The conditions that fail."""
        return tuple(c for c in self.conditions if not c.ok)

    def describe(self) -> str:
        """Multi-line human-readable summary; failures listed last with their amounts."""
        p = self.params
        lines = [
            f"Llewellyn absolute stability (thesis Sec. 4.4), worst-case round trip "
            f"{self.round_trip_delay:g} s: {'SAFE' if self.ok else 'UNSAFE'}",
            (f"  Lambda(w) with filter tau = {p.tau:.6g} s (4.28): " if p.tau > 0.0 else
             "  Lambda(w) of this tuning (tau = 0, no filter, (4.22)): ")
            + f"min {self.lambda_min:.4g} at w = {self.omega_at_lambda_min:.4g} rad/s"
            + (f", first < 0 at {self.omega_first_negative:.4g} rad/s"
               if math.isfinite(self.omega_first_negative) else "")
            + f" (grid {self.omega_min:.3g}..{self.omega_max:.4g} rad/s, {self.n_points} points)",
            f"  Lambda(w) without filter (4.22): min {self.lambda_min_unfiltered:.4g} "
            f"at w = {self.omega_at_lambda_min_unfiltered:.4g} rad/s",
            f"  (4.29) Ks = {p.Ks:.6g} N/m, K_c,tau = {self.K_c_tau:.6g} N/m "
            f"(K_c = {self.K_c:.6g} N/m): Ks/K_c,tau = {self.stiffness_ratio:.4g} "
            f"(limit {self.margin:g})",
            f"  (4.30) tau = {p.tau:.6g} s, tau_c = {self.tau_c:.6g} s: "
            f"tau/tau_c = {self.tau_ratio:.4g} (limit 1)",
            f"  (4.26) w_0 = {self.omega_0:.6g} rad/s (unfiltered envelope crossing); "
            f"Lambda >= 0 analytically above {self.omega_tail:.4g} rad/s",
        ]
        for c in self.failures:
            lines.append(f"  FAIL {c.name} {c.equation}: {c.message}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (non-finite numbers become None)."""
        return {
            "ok": self.ok,
            "round_trip_delay": self.round_trip_delay,
            "params": self.params.as_dict(),
            "lambda_min": self.lambda_min,
            "omega_at_lambda_min": self.omega_at_lambda_min,
            "lambda_min_unfiltered": self.lambda_min_unfiltered,
            "omega_at_lambda_min_unfiltered": self.omega_at_lambda_min_unfiltered,
            "omega_first_negative": _finite_or_none(self.omega_first_negative),
            "omega_first_negative_unfiltered": _finite_or_none(
                self.omega_first_negative_unfiltered
            ),
            "K_c": _finite_or_none(self.K_c),
            "K_c_tau": _finite_or_none(self.K_c_tau),
            "stiffness_ratio": self.stiffness_ratio,
            "margin": self.margin,
            "tau_c": self.tau_c,
            "tau_ratio": self.tau_ratio,
            "omega_0": self.omega_0,
            "omega_tail": _finite_or_none(self.omega_tail),
            "grid": {"omega_min": self.omega_min, "omega_max": self.omega_max,
                     "n_points": self.n_points},
            "conditions": [
                {"name": c.name, "equation": c.equation, "ok": c.ok,
                 "value": _finite_or_none(c.value), "limit": _finite_or_none(c.limit),
                 "message": c.message}
                for c in self.conditions
            ],
            "failures": [c.name for c in self.failures],
        }


def _first_negative(w: NDArray[np.float64], lam: NDArray[np.float64], atol: float) -> float:
    neg = np.flatnonzero(lam < -atol)
    return float(w[neg[0]]) if neg.size else math.nan


def _pole_conditions(p: ImpedanceParams) -> list[ConditionResult]:
    """Llewellyn's conditions 1-2 on the poles of h11 = Z_m and h22 = 1/Z_s."""
    # h11 = (Mm s^2 + Dm s + Km)/s: finite pole s = 0 iff Km > 0, residue Km.
    # h22 = s/(Ms s^2 + Ds s + Ks): poles are the roots of the denominator (the root
    # s = 0 when Ks = 0 cancels against the numerator).
    roots = np.roots([p.Ms, p.Ds, p.Ks])
    if p.Ks == 0.0:
        roots = roots[np.abs(roots) > 0.0]
    max_re = float(np.max(roots.real)) if roots.size else -math.inf
    poles_ok = max_re < 0.0
    poles = ConditionResult(
        "poles", "(Sec. 4.4, condition 1)", poles_ok, max_re, 0.0,
        f"largest real part of the poles of h11, h22: {max_re:.4g} (must be < 0 "
        f"or a simple imaginary pole)" if not poles_ok else
        f"h11, h22 stable (largest pole real part of h22 {max_re:.4g})",
    )
    imag_ok = p.Km >= 0.0
    imag = ConditionResult(
        "imaginary_poles", "(Sec. 4.4, condition 2)", imag_ok, p.Km, 0.0,
        "pole of h11 at s = 0 is simple with residue Km = "
        f"{p.Km:g} >= 0" if p.Km > 0.0 else "no imaginary-axis poles",
    )
    return [poles, imag]


def certificate(
    params: ImpedanceParams,
    round_trip_delay: float,
    *,
    margin: float = 1.0,
    points_per_period: int = 40,
) -> StabilityCertificate:
    """Evaluate Llewellyn's conditions for one tuning and the worst-case delay.

    Args:
        params: the tuning (with its filter ``tau``; 0 = unfiltered).
        round_trip_delay: worst-case round trip d_rt [s], >= 0 (the thesis takes the
            bound on d1 + d2; Lambda depends on the delay only through d_rt).
        margin: the stiffness condition requires ``K_s < margin * K_c,tau``; 1 is the
            bare (4.29), a smaller value enforces the "much less than".
        points_per_period: grid resolution of the delay oscillation.

    Returns:
        The certificate.

    Raises:
        AnalysisError: bad delay or margin.
    """
    d = _check_delay(round_trip_delay)
    m = _check_value("margin", margin, "stiffness margin", "-", allow_zero=False)
    p = params
    w = frequency_grid(p, d, points_per_period=points_per_period)
    H = hybrid_matrix(p, w, d, filtered=True)
    re11, re22, _ = llewellyn_from_hybrid(H)
    lam = llewellyn_lambda(p, w, d, filtered=True)
    lam_u = llewellyn_lambda(p, w, d, filtered=False)
    i, iu = int(np.argmin(lam)), int(np.argmin(lam_u))
    atol = LAMBDA_ATOL * p.kpkf

    K_c = critical_stiffness(p, d, tau=0.0)
    K_ct = critical_stiffness(p, d)
    ratio = p.Ks / K_ct if math.isfinite(K_ct) else 0.0
    tau_c = critical_filter_constant(p)
    tau_ratio = p.tau / tau_c
    tail = tail_frequency(p, d)

    conds = _pole_conditions(p)
    for name, re, label in (("re_h11", re11, "Re h11"), ("re_h22", re22, "Re h22")):
        j = int(np.argmin(re))
        ok = bool(re[j] >= 0.0)
        conds.append(ConditionResult(
            name, "(Sec. 4.4, condition 3)", ok, float(re[j]), 0.0,
            f"min {label} = {re[j]:.4g} at w = {w[j]:.4g} rad/s",
        ))
    lam_ok = bool(lam[i] >= -atol)
    covered = bool(tail <= w[-1])
    if lam_ok and covered:
        msg = (f"Lambda >= 0 on the grid (min {lam[i]:.3g} at {w[i]:.4g} rad/s) "
               f"and analytically above {tail:.4g} rad/s")
    elif not lam_ok:
        msg = (f"Lambda = {lam[i]:.4g} < 0 at w = {w[i]:.4g} rad/s "
               f"(as low as {lam[i] / p.kpkf:.3g} k_p k_f)")
    else:
        msg = (f"Lambda >= 0 on the grid up to {w[-1]:.4g} rad/s but its envelope "
               f"is negative at arbitrarily high frequencies (no finite tail bound)")
    conds.append(ConditionResult(
        "lambda", "(4.28)" if p.tau > 0.0 else "(4.22)", lam_ok and covered,
        float(lam[i]), 0.0, msg,
    ))
    stiff_ok = ratio < m
    conds.append(ConditionResult(
        "stiffness", "(4.29)" if p.tau > 0.0 else "(4.24)", stiff_ok, p.Ks, m * K_ct,
        f"Ks = {p.Ks:.6g} N/m "
        + (f"< {m:g} * K_c,tau = {m * K_ct:.6g} N/m (ratio {ratio:.4g})" if stiff_ok else
           f"exceeds {m:g} * K_c,tau = {m * K_ct:.6g} N/m by "
           f"{100.0 * (ratio / m - 1.0):.3g} %; Lambda < 0 near w = 0"),
    ))
    no_delay_term = d == 0.0 and p.tau == 0.0  # Lambda is the slave term alone
    filt_ok = tau_ratio >= 1.0 - REL_TOL or no_delay_term
    if no_delay_term:
        filt_msg = "no delay and no filter: Lambda has no delay term, (4.30) not needed"
    elif filt_ok:
        filt_msg = f"tau = {p.tau:.6g} s >= tau_c = {tau_c:.6g} s (ratio {tau_ratio:.4g})"
    else:
        filt_msg = (f"tau = {p.tau:.6g} s is below tau_c = {tau_c:.6g} s by "
                    f"{100.0 * (1.0 - tau_ratio):.3g} %; Lambda < 0 at high frequency")
    conds.append(ConditionResult("filter", "(4.30)", filt_ok, p.tau, tau_c, filt_msg))
    return StabilityCertificate(
        params=p,
        round_trip_delay=d,
        conditions=tuple(conds),
        lambda_min=float(lam[i]),
        omega_at_lambda_min=float(w[i]),
        lambda_min_unfiltered=float(lam_u[iu]),
        omega_at_lambda_min_unfiltered=float(w[iu]),
        omega_first_negative=_first_negative(w, lam, atol),
        omega_first_negative_unfiltered=_first_negative(w, lam_u, atol),
        K_c=K_c,
        K_c_tau=K_ct,
        stiffness_ratio=ratio,
        margin=m,
        tau_c=tau_c,
        tau_ratio=tau_ratio,
        omega_0=crossing_frequency(p),
        omega_tail=tail,
        omega_min=float(w[0]),
        omega_max=float(w[-1]),
        n_points=int(w.size),
    )


def check_params(params: ImpedanceParams, round_trip_delay: float) -> StabilityCertificate:
    """Start-up check of a ``llewellyn`` tuning: :func:`certificate` with margin 1.

    The stations refuse to start when ``not check_params(...).ok`` (unless the
    scenario asks for an unstable setting); ``describe()`` gives the message.
    """
    return certificate(params, round_trip_delay, margin=1.0)


@dataclass(frozen=True)
class FilterSearch:
    """Result of :func:`minimum_filter_constant`.

    Attributes:
        tau_c: the critical constant of (4.30) [s], where the search starts.
        tau_min: the smallest certified filter constant [s], or None when none exists.
        tau_max: the stiffness condition's bound: (4.29) holds only for ``tau`` below
            it [s] (``K_c,tau`` falls with tau); ``inf`` without delay.
        certificate: at ``tau_min``, or at the last tau tried when none exists.
        reason: a plain sentence saying what was found.
    """

    tau_c: float
    tau_min: float | None
    tau_max: float
    certificate: StabilityCertificate
    reason: str

    @property
    def found(self) -> bool:
        return self.tau_min is not None


def minimum_filter_constant(params: ImpedanceParams, round_trip_delay: float, *,
                            margin: float = 1.0, n_grid: int = 160,
                            rel_tol: float = 1e-5) -> FilterSearch:
    """The smallest filter constant tau that the certificate accepts (``tau = "auto"``).

    (4.29) and (4.30) are necessary, not sufficient: for some tunings the delayed
    Lambda (4.28) dips below zero at mid frequencies for tau just above tau_c. The
    search starts at tau_c (below it (4.30) fails); the stiffness condition (4.29),
    ``K_s < margin K_c,tau`` with ``K_c,tau = 2 sqrt(D_m D_s / (k_p k_f)) / (2 tau + d_rt)``,
    bounds tau from above by ``tau_max``. It certifies on a geometric grid of
    ``n_grid`` points in ``[tau_c, tau_max)``; the first certified point and the one
    before it bracket the smallest certified tau, which bisection refines to
    ``rel_tol``. None exists when ``tau_max <= tau_c`` (proved by the two bounds) or
    when no grid point certifies (the reason names the failing condition).

    Args:
        params: the tuning (its ``tau`` is ignored).
        round_trip_delay: worst-case round trip d_rt [s].
        margin: as in :func:`certificate`.
        n_grid: grid points between tau_c and tau_max (or 1000 tau_c).
        rel_tol: relative width of the final bracket.
    """
    d = _check_delay(round_trip_delay)
    m = _check_value("margin", margin, "stiffness margin", "-", allow_zero=False)
    tau_c = critical_filter_constant(params)
    k_bound = 2.0 * math.sqrt(params.Dm * params.Ds / params.kpkf) / m  # m K_c,tau (2 tau + d)
    tau_max = 0.5 * (k_bound / params.Ks - d) if params.Ks > 0.0 else math.inf

    def cert(tau: float) -> StabilityCertificate:
        return certificate(params.replace(tau=tau), d, margin=m)

    first = cert(tau_c)
    if first.ok:
        return FilterSearch(tau_c, tau_c, tau_max, first, "tau_c of (4.30) certifies: tau_min = tau_c")
    if tau_max <= tau_c:
        return FilterSearch(
            tau_c, None, tau_max, first,
            f"no filter constant exists: (4.30) needs tau >= tau_c = {tau_c:.6g} s but (4.29) "
            f"needs tau < {tau_max:.6g} s (K_s = {params.Ks:g} N/m against K_c,tau)")
    hi_end = tau_max if math.isfinite(tau_max) else 1000.0 * tau_c
    grid = tau_c * (hi_end / tau_c) ** (np.arange(1, n_grid + 1) / n_grid)
    grid[-1] = hi_end * (1.0 - 1e-9) if math.isfinite(tau_max) else grid[-1]
    lo, last = tau_c, first
    for tau in grid:
        c = cert(float(tau))
        if c.ok:
            hi, c_hi = float(tau), c
            while hi - lo > rel_tol * hi:
                mid = 0.5 * (lo + hi)
                c_mid = cert(mid)
                if c_mid.ok:
                    hi, c_hi = mid, c_mid
                else:
                    lo = mid
            return FilterSearch(tau_c, hi, tau_max, c_hi,
                                f"tau_min = {hi:.6g} s = {hi / tau_c:.4g} tau_c "
                                f"(tau_c = {tau_c:.6g} s does not certify: "
                                f"{', '.join(f.name for f in first.failures)})")
        lo, last = float(tau), c
    fails = sorted({f.name for f in last.failures} | {f.name for f in first.failures})
    return FilterSearch(
        tau_c, None, tau_max, last,
        f"no filter constant certifies for a {d:g} s round trip: none of {n_grid} values in "
        f"[tau_c = {tau_c:.6g} s, {hi_end:.6g} s) passes ({', '.join(fails)} fail)"
        + (f"; above {tau_max:.6g} s (4.29) fails" if math.isfinite(tau_max) else ""))
