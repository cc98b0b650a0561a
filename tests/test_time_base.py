"""One time base (clock offset by ping-pong, common start) and logs that validate
against their own JSON schemas (issue 11, items 1 and 3).

The two-namespace run (slave started late, clock skewed) is in test_processes.py."""

from __future__ import annotations

import json
import random
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from _support import SHORT_PRESS, make_scenario, validate_log
from teleop.channel.clock_sync import (CTL_PING, ClockSyncError, Exchange, TimeBase, best_exchange,
                                      check_skew_window, simulated_time_base, synchronise)
from teleop.common.runtime.mcaplog import read_arrays, read_metadata
from teleop.common.wire.messages import decode_control
from teleop.runner import run_inprocess

MS = 1_000_000


def test_exchange_bounds_the_offset_by_half_the_round_trip() -> None:
    """(NTP) theta = ((t2-t1)+(t3-t4))/2 lies within rtt/2 of the truth, for any split
    of the round trip between the two paths; the best exchange is the shortest."""
    rng = random.Random(3)
    truth = 137 * MS  # slave clock - master clock
    exchanges = []
    for _ in range(50):
        t1 = rng.randrange(10**12)  # slave clock
        up, down, turn = rng.randrange(50_000, 5 * MS), rng.randrange(50_000, 5 * MS), rng.randrange(10**5)
        t2 = t1 - truth + up  # master clock
        t3 = t2 + turn
        t4 = t3 + truth + down
        e = Exchange(t1, t2, t3, t4)
        assert e.rtt_ns == up + down
        assert abs(e.offset_ns - truth) <= e.rtt_ns / 2
        assert e.offset_ns == pytest.approx(truth + (down - up) / 2)
        exchanges.append(e)
    best = best_exchange(exchanges)
    assert best.rtt_ns == min(e.rtt_ns for e in exchanges)


class _Wire:
    """One direction of an in-memory control channel with a one-way latency (and the
    first ``lose`` pings lost), read by polling like the Zenoh FIFO."""

    def __init__(self, latency_s: float, lose: int = 0) -> None:
        self.q: deque[tuple[float, bytes]] = deque()
        self.latency = latency_s
        self.lose = lose
        self.lock = threading.Lock()

    def put(self, data: bytes) -> None:
        msg = decode_control(data)
        if self.lose and msg is not None and msg["type"] == CTL_PING:
            self.lose -= 1
            return
        with self.lock:
            self.q.append((time.monotonic() + self.latency, data))

    def recv(self) -> bytes | None:
        with self.lock:
            if self.q and self.q[0][0] <= time.monotonic():
                return self.q.popleft()[1]
        return None


def test_synchronise_recovers_a_skewed_clock_and_agrees_one_start() -> None:
    skew = 137 * MS
    up, down = _Wire(0.0005, lose=2), _Wire(0.002)  # asymmetric paths, two pings lost
    out: dict[str, object] = {}

    def master() -> None:
        out["master"] = synchronise("master", down.put, up.recv, lead_s=0.1, timeout_s=10)

    th = threading.Thread(target=master)
    th.start()
    slave = synchronise("slave", up.put, down.recv, exchanges=8, lead_s=0.1, timeout_s=10,
                        clock=lambda: time.time_ns() + skew)
    th.join(10)
    m = out["master"]
    assert slave.start_ns == m.start_ns  # type: ignore[attr-defined]
    assert (slave.offset_ns, slave.uncertainty_ns) == (m.offset_ns, m.uncertainty_ns)  # type: ignore[attr-defined]
    assert slave.exchanges == 8
    # The asymmetry (0.5 ms up, 2 ms down) biases the estimate by (2 - 0.5) / 2 ms at
    # most, and the bound covers it.
    assert abs(slave.offset_ns - skew) <= slave.uncertainty_ns
    assert slave.uncertainty_ns >= 1.25 * MS
    # The start is on the master's clock, a lead after now; the slave reads it through
    # its offset.
    assert abs(skew + slave.to_reference_ns) <= slave.uncertainty_ns
    assert 0 < slave.start_ns - time.time_ns() < 100 * MS


def test_the_receive_window_must_cover_the_offset_uncertainty() -> None:
    """[limits] clock_skew (0.02 s by default, issue 10's follow-up) is how far a stamp may
    lead the receiver's clock; a time base known less well than that is refused at
    start, naming the key, rather than rejecting genuine packets as "future"."""
    check_skew_window(TimeBase("slave", 1, 5 * MS, 19 * MS, 38 * MS, 16), 0.02)
    with pytest.raises(ClockSyncError, match=r"limits\.clock_skew.*at least 0\.042 s"):
        check_skew_window(TimeBase("slave", 1, 5 * MS, 21 * MS, 42 * MS, 16), 0.02)
    check_skew_window(simulated_time_base("slave"), 0.0)  # lockstep: times are simulated


LOCKSTEP = [*SHORT_PRESS, "scenario.duration=2.5", 'scenario.clock="lockstep"']
LOSSY = ["channel.master_to_slave.loss={kind=\"bernoulli\", p=0.05}",
         "channel.slave_to_master.loss={kind=\"bernoulli\", p=0.05}"]
JITTER_TDP = ['scheme={name="tdp"}', 'channel.master_to_slave.delay={kind="jitter", base=0.02, spread=0.03}']


@pytest.mark.parametrize(("variant", "event"), [(LOSSY, "dropped"), (JITTER_TDP, "overtaken")])
def test_lockstep_logs_validate_and_keep_simulated_times(tmp_path: Path, variant: list[str], event: str) -> None:
    run_inprocess(make_scenario(*LOCKSTEP, *variant), log_dir=tmp_path, memory=False)
    for role, topics in (("master", {"/master/state", "/channel/rx", "/scheme"}),
                         ("slave", {"/slave/state", "/channel/rx"})):
        path = tmp_path / f"{role}.mcap"
        counts = validate_log(path)
        assert topics <= set(counts) and min(counts.values()) > 0, counts
        state = read_arrays(path, [f"/{role}/state"])[f"/{role}/state"]
        np.testing.assert_allclose(state["log_time"], state["t"], atol=1e-12)  # simulated: log_time = t
        clock = read_metadata(path)["clock"]
        assert (clock["clock"], clock["log_time_origin_ns"], clock["offset_ns"]) == ("simulated", "0", "0")
    rx = read_arrays(tmp_path / "slave.mcap", ["/channel/rx"])["/channel/rx"]
    # the events whose delays are undefined (null in the log, nan here) are there
    assert np.isnan(rx["lateness"][rx["event"] == event]).all() and (rx["event"] == event).sum() > 10


def test_a_rejected_packet_record_validates(tmp_path: Path) -> None:
    """A rejected packet has no stamp and no delays: its record still validates."""
    from teleop.common.runtime.mcaplog import McapLog
    from teleop.common.runtime.node import StationNode

    with McapLog(tmp_path / "slave.mcap") as log:
        node = StationNode("slave", make_scenario(*LOCKSTEP), send=lambda b: None, schedule="stamp", log=log)
        node.link.ingest(b"\x81\xa1v\x07", 0)  # a msgpack map of another schema version
        node.close()
    assert validate_log(tmp_path / "slave.mcap") == {"/channel/rx": 1}
    rx = read_arrays(tmp_path / "slave.mcap", ["/channel/rx"])["/channel/rx"]
    assert list(rx["event"]) == ["rejected"] and np.isnan(rx["stamp"]).all()


def test_realtime_logs_validate_with_absolute_log_times(station_pair, tmp_path: Path) -> None:
    before = time.time_ns()
    out = station_pair([*SHORT_PRESS, "scenario.duration=2.0", 'scenario.clock="realtime"',
                        "channel.master_to_slave.loss={kind=\"bernoulli\", p=0.05}"], tmp_path / "rt")
    after = time.time_ns()
    starts = set()
    for role in ("master", "slave"):
        path = out / f"{role}.mcap"
        counts = validate_log(path)
        assert {f"/{role}/state", "/channel/rx", "/loop"} <= set(counts), counts
        clock = read_metadata(path)["clock"]
        origin = int(clock["log_time_origin_ns"])
        starts.add(origin)
        assert before < origin < after
        state = read_arrays(path, [f"/{role}/state"])[f"/{role}/state"]
        np.testing.assert_allclose(state["log_time"] - origin * 1e-9, state["t"], atol=1e-6)
        rep = json.loads((out / f"{role}.json").read_text())
        assert rep["time_base"]["start_ns"] == origin
    assert len(starts) == 1, "both logs share the common start instant"
    rx = read_arrays(out / "slave.mcap", ["/channel/rx"])["/channel/rx"]
    assert (rx["event"] == "dropped").any()
