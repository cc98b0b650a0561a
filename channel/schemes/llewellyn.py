"""``llewellyn``: Llewellyn-tuned impedances with force-feedback filtering (Sec. 4.4.3).

The master port filters the delayed slave force with the second-order low-pass of
(4.27), ``F_e^d,f = F_e^d / (1 + s tau)^2``, discretised at the master period with a
zero-order hold (the matrix exponential of scipy.linalg); the slave port passes the
master signals through. ``tau``
is given, or ``"auto"`` (the default): the smallest tau the certificate accepts for
the scenario's round trip (:func:`~teleop.common.analysis.llewellyn.minimum_filter_constant`:
tau_c of (4.30) when that certifies, else a search above it). When no tau exists the
start-up check fails saying so (or, with ``allow_unstable``, runs at tau_c).

At start-up the tuning (``[impedance]`` plus tau) is checked against the scenario's
worst-case round-trip delay (the two directions' delay bounds added, or the
``round_trip_delay`` the tuning was made for, whichever is larger) with the
Llewellyn certificate of :mod:`teleop.common.analysis.llewellyn`; an unsafe tuning is refused
with the failing condition unless ``scenario.allow_unstable = true``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.linalg import expm
from teleop.channel.schemes.base import (
    MasterPort,
    MasterView,
    Scheme,
    SlavePort,
    SlaveReference,
    SlaveView,
    reference_from,
)
from teleop.common.analysis.llewellyn import (
    ImpedanceParams,
    certificate,
    minimum_filter_constant,
)
from teleop.common.errors import AnalysisError, ConfigError
from teleop.common.validate import number
from teleop.common.wire.messages import Message


def impedance_params(scenario: Any, tau: float = 0.0) -> ImpedanceParams:
    """The scenario's ``[impedance]`` as :class:`ImpedanceParams` (scalar, per axis)."""
    imp = scenario.impedance
    try:
        return ImpedanceParams(Mm=imp.Mm, Dm=imp.Dm, Km=imp.Km, Ms=imp.Ms, Ds=imp.Ds,
                               Ks=imp.Ks, kp=imp.kp, kf=imp.kf, tau=tau)
    except AnalysisError as exc:
        raise ConfigError(f"impedance.{exc.parameter}", str(exc)) from exc


class ForceFilter:
    """Discrete second-order low-pass 1/(1 + s tau)^2 per axis (4.27).

    Args:
        tau: time constant [s]; 0 gives the identity.
        dt: sample period [s].
        dof: number of axes.
    """

    def __init__(self, tau: float, dt: float, dof: int) -> None:
        self.tau = tau
        if tau > 0:
            # controllable canonical form of 1 / (tau^2 s^2 + 2 tau s + 1)
            a = 1.0 / tau
            A = np.array([[-2.0 * a, -a * a], [1.0, 0.0]])
            B = np.array([1.0, 0.0])
            # zero-order hold: expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, 1]]
            M = np.zeros((3, 3))
            M[:2, :2], M[:2, 2] = A * dt, B * dt
            E = expm(M)
            # plain floats: a 2-state update per axis is cheaper than numpy calls
            (self._a11, self._a12), (self._a21, self._a22) = E[:2, :2].tolist()
            self._b1, self._b2 = E[:2, 2].tolist()
            self._c2 = a * a  # y = c2 * x2 (C = [0, 1/tau^2], D = 0)
        self._x1 = [0.0] * dof
        self._x2 = [0.0] * dof

    def step(self, u: np.ndarray) -> np.ndarray:
        """Filters one sample ``u`` (dof,) and returns the output (dof,)."""
        if self.tau <= 0:
            return u
        x1, x2 = self._x1, self._x2
        y = np.empty(len(x1))
        for k in range(len(x1)):
            uk = float(u[k])
            a, b = x1[k], x2[k]
            y[k] = self._c2 * b
            x1[k] = self._a11 * a + self._a12 * b + self._b1 * uk
            x2[k] = self._a21 * a + self._a22 * b + self._b2 * uk
        return y


class FilteredMasterPort(MasterPort):
    """Filters the (held) delayed slave force at every master step."""

    internal_fields = ("F_raw", "F_filtered")

    def __init__(self, tau: float, dt: float, dof: int) -> None:
        self._filter = ForceFilter(tau, dt, dof)
        self._zero = np.zeros(dof)
        self._raw = self._zero
        self._out = self._zero

    def feedback(self, msg: Message | None, fresh: bool, view: MasterView, dt: float) -> np.ndarray:
        self._raw = self._zero if msg is None else msg.data["F_e"]
        self._out = self._filter.step(self._raw)
        return self._out

    def internals(self) -> dict[str, float]:
        return {"F_raw": float(self._raw[0]), "F_filtered": float(self._out[0])}


class PassSlavePort(SlavePort):
    def reference(self, msg: Message, fresh: bool, view: SlaveView, dt: float) -> SlaveReference:
        return reference_from(msg)


class LlewellynScheme(Scheme):
    """Force-feedback filtered three-plus-one channels.

    Attributes:
        tau: filter time constant [s].
        certificate: the stability certificate of the tuning at start-up.
    """

    name = "llewellyn"

    def __init__(self, tau: float) -> None:
        self.tau = tau
        self.certificate: Any = None
        self.search: Any = None  # the tau = "auto" search (FilterSearch), if any

    @classmethod
    def from_config(cls, table: Mapping[str, Any], scenario: Any) -> LlewellynScheme:
        extra = sorted(set(table) - {"name", "tau", "round_trip_delay"})
        if extra:
            raise ConfigError(f"scheme.{extra[0]}",
                              "unknown key for scheme 'llewellyn'; known: round_trip_delay, tau")
        from teleop.channel.delay import max_delay

        declared = number(table.get("round_trip_delay", 0.0), "scheme.round_trip_delay", lo=0.0)
        d_rt = max(declared, max_delay(scenario, "master_to_slave") + max_delay(scenario, "slave_to_master"))
        raw = table.get("tau", "auto")
        search = None
        if raw == "auto":
            search = minimum_filter_constant(impedance_params(scenario), d_rt)
            tau = search.tau_min if search.tau_min is not None else search.tau_c
        else:
            tau = number(raw, "scheme.tau", lo=0.0)
        scheme = cls(tau)
        scheme.search = search
        cert = certificate(impedance_params(scenario, tau), d_rt)
        scheme.certificate = cert
        if not cert.ok and not scenario.scenario.allow_unstable:
            head = (f"tau = \"auto\": {search.reason}" if search is not None else
                    f"the llewellyn tuning is not absolutely stable for a {d_rt:g} s round trip")
            raise ConfigError(
                "scheme.tau" if search is not None else "scheme",
                f"{head} (set scenario.allow_unstable = true to run it anyway):\n{cert.describe()}",
            )
        return scheme

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "tau": self.tau}
        if self.certificate is not None:
            out["certified"] = bool(self.certificate.ok)
        return out

    def master_port(self, dof: int, dt: float) -> MasterPort:
        return FilteredMasterPort(self.tau, dt, dof)

    def slave_port(self, dof: int, dt: float) -> SlavePort:
        return PassSlavePort()
