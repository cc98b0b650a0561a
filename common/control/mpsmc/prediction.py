"""Actuation-delay predictor of thesis Sec. 3.6.4, (3.72)-(3.74).

With a known delay of d periods the torque computed at tick k acts from tick k+d.
Assuming the perfectly feedback-linearised dynamics, the joints are a chain of
integrators driven by the auxiliary control v (3.72); the state d periods ahead is
obtained by propagating the measured state with the d commands already sent but not
yet applied (3.74):

    z*_{k+d} = H^d z_k + Σ_{j=0}^{d-1} H^{d-1-j} G v_{k-d+j}

with H, G the exact zero-order-hold discretisation of a triple integrator. Only q and
q̇ are needed (the ∫q row of z is not used by the controller).

Two predictions are kept, because the two halves of the controller need different
ones (a deviation from the text, which uses v for both):

* the *state* used by the MPC layer and the inverse dynamics (3.75), (3.77) is
  propagated with the nominal controls v_0: under the sliding mode the arm moves as
  q̈ = v_0 (Prop. 3.4.2), while v_smc ≈ -B̂⁻¹(B̃ v_0 + ñ) only cancels the disturbance.
  Propagating with v = v_0 + v_smc shifts the predicted velocity by d T_s v_smc
  (0.08 rad/s for 10 rad/s² of compensation at d = 2, T_s = 4 ms), which the
  impedance's damping turns into a steady position error (measured on Sec. 3.7.4:
  37 mm with v, see tests);
* the *sliding variable* (3.76) is propagated with v, so that the super-twisting loop
  accounts for the corrections already in flight (a Smith predictor of the sliding
  dynamics Σ̇_q = v_smc + disturbance): this is what removes the limit cycle.
"""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["DelayPredictor"]


class DelayPredictor:
    """Keeps the last d commands and predicts (q, q̇) d periods ahead.

    Args:
        n: number of joints.
        d: delay in periods (>= 1).
        dt: period T_s [s].
    """

    def __init__(self, n: int, d: int, dt: float) -> None:
        self.n, self.d, self.dt = n, int(d), float(dt)
        self._v0: deque[np.ndarray] = deque(maxlen=self.d)
        self._v: deque[np.ndarray] = deque(maxlen=self.d)

    def reset(self) -> None:
        """Forget the commands in flight (the first command will be taken as held before t_0)."""
        self._v0.clear()
        self._v.clear()

    @property
    def pending(self) -> tuple[np.ndarray, ...]:
        """Auxiliary controls v sent and not yet applied, oldest first (v_{k-d} ... v_{k-1})."""
        return tuple(self._v)

    def _propagate(self, q: np.ndarray, qdot: np.ndarray, hist: deque) -> tuple[np.ndarray, np.ndarray]:
        qq = np.array(q, dtype=float)
        vv = np.array(qdot, dtype=float)
        h = self.dt
        for a in hist:
            qq = qq + h * vv + 0.5 * h * h * a
            vv = vv + h * a
        return qq, vv

    def predict(self, q: np.ndarray, qdot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Predictions of (3.74) d periods ahead.

        Right after a reset no command is in flight and the measured state is
        returned; :meth:`push` then fills the line with the first command, matching a
        plant whose delay line was primed with it
        (:meth:`~teleop.common.sim.plants.mujoco_plant.MujocoPlant.prime_delay`).

        Returns:
            ``(q*, q̇*)`` propagated with the nominal controls v_0 (state of the MPC
            layer), and ``q̇*_v`` propagated with the total auxiliary controls v
            (velocity of the sliding variable); each shape (n,).
        """
        q0, qd0 = self._propagate(q, qdot, self._v0)
        _, qdv = self._propagate(q, qdot, self._v)
        return q0, qd0, qdv

    def push(self, v0: np.ndarray, v: np.ndarray) -> None:
        """Record the nominal and total auxiliary controls just sent."""
        for hist, a in ((self._v0, v0), (self._v, v)):
            a = np.array(a, dtype=float)
            while len(hist) < self.d - 1:
                hist.append(a)
            hist.append(a)

    def __repr__(self) -> str:
        return f"DelayPredictor(d={self.d}, dt={self.dt})"
