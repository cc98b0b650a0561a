"""Loop statistics in constant memory (issue 10, item 6): run-long quantiles from a
fixed log histogram agree with the exact ones within its 1 % bins."""

from __future__ import annotations

import numpy as np
from teleop.common.runtime.drivers import LogHistogram, LoopStats


def test_quantiles_match_numpy_within_bin_width() -> None:
    x = np.random.default_rng(3).lognormal(-9.0, 1.5, 50_000)
    h = LogHistogram()
    for v in x:
        h.add(float(v))
    for q in (0.5, 0.9, 0.99):
        assert abs(h.quantile(q) / np.percentile(x, 100 * q) - 1.0) < 0.015, q
    assert h.max == x.max() and h.n == len(x)


def test_memory_is_fixed_however_many_steps() -> None:
    st = LoopStats()
    size = st.step_times.counts.nbytes + st.period_errors.counts.nbytes
    for k in range(200_000):
        st.step_times.add(1e-5 * (1 + k % 7))
        st.period_errors.add(-2e-6 * (k % 5))
    assert st.step_times.counts.nbytes + st.period_errors.counts.nbytes == size
    d = st.as_dict()
    assert 1e-5 <= d["step_time_p50_s"] <= 7e-5 and d["period_jitter_max_s"] == 8e-6


def test_empty_and_out_of_range_values() -> None:
    h = LogHistogram()
    assert h.quantile(0.99) == 0.0
    h.add(0.0)
    h.add(1e6)  # beyond the last bin: clamped, the max stays exact
    assert h.quantile(0.5) == 1e-8 and h.max == 1e6
