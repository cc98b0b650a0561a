"""Actuation-delay predictor (3.72)-(3.74)."""

from __future__ import annotations

import numpy as np
from teleop.common.control.mpsmc import DelayPredictor


def test_prediction_is_the_exact_integrator_chain():
    p = DelayPredictor(2, 2, 0.004)
    q, qd = np.array([0.1, 0.2]), np.array([1.0, -1.0])
    q0, qd0, qdv = p.predict(q, qd)  # nothing in flight yet: the measured state
    np.testing.assert_array_equal(q0, q)
    a1, a2 = np.array([2.0, 0.0]), np.array([4.0, 1.0])
    p.push(a1, a1 + 1.0)
    p.push(a2, a2 + 1.0)
    q0, qd0, qdv = p.predict(q, qd)
    h = 0.004
    qe = q + h * qd + 0.5 * h * h * a1
    qde = qd + h * a1
    qe = qe + h * qde + 0.5 * h * h * a2
    qde = qde + h * a2
    np.testing.assert_allclose(q0, qe)
    np.testing.assert_allclose(qd0, qde)
    # the sliding-variable prediction uses the total control v (here v0 + 1)
    np.testing.assert_allclose(qdv, qd + h * (a1 + 1 + a2 + 1))


def test_first_command_primes_the_line_and_old_ones_leave():
    p = DelayPredictor(1, 3, 0.01)
    p.push(np.array([1.0]), np.array([1.0]))
    assert [float(v[0]) for v in p.pending] == [1.0, 1.0, 1.0]
    p.push(np.array([2.0]), np.array([2.0]))
    assert [float(v[0]) for v in p.pending] == [1.0, 1.0, 2.0]
    p.reset()
    assert p.pending == ()
