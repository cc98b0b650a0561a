"""The receive path against hostile packets (issue 10, part A), unit level: run identity,
the link's sequence/time window, plausibility, O(1) loss decisions, u64 sequence
numbers in the log, the slave's contact reflex and the master's force clamp."""

from __future__ import annotations

import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from _support import make_scenario
from teleop.channel.loss import make_loss_model
from teleop.channel.run_identity import HelloState, new_run_id, run_id_of
from teleop.common.errors import ConfigError
from teleop.common.runtime.mcaplog import McapLog, read_topic_arrays
from teleop.common.runtime.node import StationNode
from teleop.common.scenario.safety import safety_limits
from teleop.common.wire.ports import SCHEMA_VERSION

import teleop.master  # noqa: F401  (registers the station factories)
import teleop.slave  # noqa: F401

RUN = 0x1234_5678_9ABC_DEF0


def slave_node(*overrides: str) -> StationNode:
    """A slave node of the default scenario (1 kHz master -> 1 ms peer period)."""
    return StationNode("slave", make_scenario(*overrides), send=lambda b: None, schedule="stamp", run_id=RUN,
                       memory=True)


def master_packet(seq: int, *, x: float | None = None, run: int = RUN, t: float | None = None,
                  step: int | None = None, **over: object) -> bytes:
    """A master state packet of the default scenario (dof 1, llewellyn: no extra fields)."""
    msg = {"v": SCHEMA_VERSION, "type": "master_state", "run": run, "seq": seq,
           "step": seq if step is None else step, "t": seq * 1e-3 if t is None else t, "wall": 0,
           "x_m": [0.0 if x is None else x], "v_m": [0.0], "F_h": [0.0], "F_ed": [0.0]}
    msg.update(over)
    return msgpack.packb(msg)


# ------------------------------------------------------------------ run identity
def test_both_nonces_make_the_run_id_and_a_wrong_hello_is_ignored() -> None:
    m, s = HelloState("master", "fp"), HelloState("slave", "fp")
    assert m.nonce != s.nonce and len(m.nonce) == 16
    # a stranger with another scenario, and one without a nonce: ignored, nothing adopted
    assert not m.on_hello({"fingerprint": "other", "nonce": b"x" * 16, "heard": m.nonce})
    assert not m.on_hello({"fingerprint": "fp", "nonce": "not bytes", "heard": None})
    assert m.ignored == 2 and m.peer_nonce is None and not m.done
    assert m.on_hello({"fingerprint": "fp", **{k: v for k, v in s.hello_fields().items() if k != "fingerprint"}})
    assert s.on_hello(m.hello_fields()) and s.done  # the master's hello already echoes the slave's nonce
    assert not m.done  # the slave's hello it heard did not echo the master's yet
    m.on_hello(s.hello_fields())
    assert m.done and m.run_id == s.run_id == run_id_of(m.nonce, s.nonce)
    # a second "slave" answering later does not replace the adopted one
    assert not m.on_hello({"fingerprint": "fp", "nonce": b"r" * 16, "heard": m.nonce})
    assert m.run_id == s.run_id
    assert run_id_of(m.nonce, s.nonce) != run_id_of(s.nonce, m.nonce)
    assert new_run_id() != new_run_id()


def test_a_packet_of_another_run_is_rejected_and_counted() -> None:
    node = slave_node()
    link = node.link
    assert link.accept(master_packet(1, run=RUN + 1), 1_000_000) is None
    assert link.accept(master_packet(1), 1_000_000) is not None
    assert link.stats.rejected_by_reason == {"run": 1}


# ------------------------------------------------------- sequence and time sanity
@pytest.mark.parametrize(("packet", "reason"), [
    (master_packet(2**64 - 1, t=0.0), "horizon"),   # u64 max: beyond the run
    (master_packet(2**62, t=0.0), "horizon"),
    (master_packet(5000, t=5.0), "future"),         # within the run, 4 s ahead of the receiver
    (master_packet(5, step=6), "step"),
    (master_packet(5, t=1e300), "envelope"),        # not even a stamp
    (master_packet(5, t=0.5), "stamp"),
    (master_packet(5, t=5e-3 + 1e-5), "stamp"),
    (master_packet(5, t=-1e-300), "stamp"),
])
def test_numbers_outside_the_window_are_rejected(packet: bytes, reason: str) -> None:
    node = slave_node()
    link = node.link
    now = 1_000_000_000  # the receiver is at 1 s
    assert link.accept(packet, now) is None
    assert link.stats.rejected_by_reason == {reason: 1}
    assert link.peer_clock_ns == -1  # a rejected packet moves nothing
    # genuine traffic right after is taken
    msg = link.accept(master_packet(1000), now)
    assert msg is not None and link.peer_clock_ns == 1_000_000_000
    link.admit(msg, now)
    assert link.deliver(now + 10**9) is msg


def test_the_window_follows_the_receivers_clock_and_stale_packets_are_rejected() -> None:
    node = slave_node()
    link, sanity = node.link, node.link.sanity
    lo, hi = sanity.window(2_000_000_000)
    safe = node.safety
    assert hi == 2000 + round(safe.clock_skew * 1e3) + 2 * 5  # lockstep adds a period of each side
    assert lo == 2000 - round((safe.max_latency + safe.clock_skew) * 1e3) - 2 * 5
    assert link.accept(master_packet(hi + 1, x=0.0), 2_000_000_000) is None
    assert link.accept(master_packet(lo - 1, x=0.0), 2_000_000_000) is None
    assert link.stats.rejected_by_reason == {"future": 1, "stale": 1}
    # after a long outage the genuine sender is heard again at once (no lock-out)
    assert link.accept(master_packet(8000), 8_000_000_000) is not None


def test_seen_sequence_numbers_stay_bounded() -> None:
    node = slave_node("scenario.duration=100.0")
    link = node.link
    for k in range(0, 60_000, 1):
        msg = link.accept(master_packet(k), k * 1_000_000)
        link.admit(msg, k * 1_000_000)
    assert link.stats.rejected == 0 and link.stats.duplicate == 0
    assert len(link._seen) <= link._seen_cap
    replay = link.accept(master_packet(59_990), 60_000_000_000)
    link.admit(replay, 60_000_000_000)
    assert link.stats.duplicate == 1


# ------------------------------------------------------------ plausibility
def test_workspace_and_jumps_are_rejected_and_the_anchor_moves_only_on_accepted_states() -> None:
    node = slave_node()
    safe = node.safety
    assert safe.workspace == pytest.approx(0.35) and safe.velocity == pytest.approx(3.5)
    now = 1_000_000_000
    link2 = node.link
    assert link2.accept(master_packet(1000, x=safe.workspace * 1.01), now) is None
    assert link2.accept(master_packet(1000, x=-safe.workspace * 1.01), now) is None
    assert link2.stats.rejected_by_reason == {"workspace": 2}
    assert link2.accept(master_packet(1000, x=0.1), now) is not None
    # one period later, a jump of 1 cm is beyond 3.5 m/s x 1 ms + 5 mm
    assert link2.accept(master_packet(1001, x=0.11), now) is None
    assert link2.stats.rejected_by_reason["jump"] == 1
    assert link2.accept(master_packet(1001, x=0.1 + 0.005), now) is not None  # within the margin
    # the edge of the limits right after: rejected, and the genuine stream goes on
    assert link2.accept(master_packet(1002, x=safe.workspace * 0.999), now) is None
    assert link2.accept(master_packet(1002, x=0.1051), now) is not None
    assert link2.stats.rejected_by_reason == {"workspace": 2, "jump": 2}


def test_derived_limits_and_new_keys_are_validated() -> None:
    sc = make_scenario()
    safe = safety_limits(sc)
    assert (safe.master_force, safe.slave_force, safe.force) == (20.0, 15.0, 200.0)
    assert safe.master_force > 7.4  # above a genuine run's peak
    # a stiffer wall's genuine impact is higher: the derived limits follow it (Fig. 4.5's 6e5 N/m)
    stiff = safety_limits(make_scenario("slave.environment.stiffness=6e5"))
    assert stiff.slave_force == pytest.approx(1.5 * 0.25 * (6e5 * 0.2) ** 0.5)
    assert stiff.master_force == pytest.approx(1.33 * stiff.slave_force)
    assert safety_limits(make_scenario("master.max_force=35", "slave.max_force=12")).master_force == 35.0
    wide = safety_limits(make_scenario("limits.workspace=2.0", "limits.velocity=3.0", "limits.force=500"))
    assert (wide.workspace, wide.velocity, wide.force) == (2.0, 3.0, 500.0)
    for key, bad in [("limits.workspace", -1), ("limits.velocity", "fast"), ("limits.clock_skew", 1e9),
                     ("limits.max_latency", 0), ("master.max_force", 2e6), ("slave.max_force", -3.0),
                     ("limits.position", 10.0)]:
        with pytest.raises(ConfigError) as info:
            make_scenario(f"{key}={bad!r}".replace("'", '"'))
        assert info.value.key == key


# ---------------------------------------------------------------- loss O(1)
def test_gilbert_elliott_decides_any_seq_in_bounded_time() -> None:
    m = make_loss_model({"kind": "gilbert_elliott", "p_gb": 0.01, "p_bg": 0.25}, seed=4)
    t0 = time.process_time()
    for seq in (2**64 - 1, 2**62, 10**15, 2**64 - 2, 12345):
        assert m.lost(seq) in (True, False)
    elapsed = time.process_time() - t0
    # a chain generated up to 2^62 would never finish; one epoch is 256 blocks
    assert elapsed < 30.0
    again = make_loss_model({"kind": "gilbert_elliott", "p_gb": 0.01, "p_bg": 0.25}, seed=4)
    assert [again.lost(s) for s in (12345, 2**62, 2**64 - 1)] == [m.lost(s) for s in (12345, 2**62, 2**64 - 1)]


# --------------------------------------------------------------- u64 in the log
def test_u64_sequence_numbers_in_the_log(tmp_path: Path) -> None:
    with McapLog(tmp_path / "x.mcap") as log:
        log.add_topic("/channel/rx", {"t": "number", "seq": "integer"})
        for seq in (0, 2**63 - 1, 2**64 - 1):
            log.write("/channel/rx", 1, {"t": 0.0, "seq": seq})
    seqs = read_topic_arrays(tmp_path / "x.mcap", "/channel/rx")["seq"]
    assert seqs.dtype == np.uint64 and int(seqs[-1]) == 2**64 - 1
    with McapLog(tmp_path / "y.mcap") as log:
        log.add_topic("/channel/rx", {"t": "number", "seq": "integer"})
        log.write("/channel/rx", 1, {"t": 0.0, "seq": -1})
        log.write("/channel/rx", 1, {"t": 0.0, "seq": 2**64 - 1})
    assert read_topic_arrays(tmp_path / "y.mcap", "/channel/rx")["seq"].tolist() == [-1, 2**64 - 1]


# ------------------------------------------------------- safety envelope in the node
def _forged_push(*overrides: str) -> tuple[StationNode, np.ndarray]:
    """A slave fed a forged but plausible master stream: the reference walks at 1 m/s
    (inside the 3.5 m/s limit) to 0.3 m (inside the workspace) with F_h = 39 N (inside
    the 200 N bound), which (4.12) turns into a 95 m/s^2 feed-forward into the wall."""
    node = slave_node("scenario.duration=2.0", *overrides)
    link = node.link
    for k in range(500):
        t_ns = k * node.period_ns
        seq = t_ns // 1_000_000
        msg = link.accept(master_packet(seq, x=min(0.3, seq * 1e-3), v_m=[1.0], F_h=[39.0]), t_ns)
        assert msg is not None
        link.admit(msg, t_ns)
        node.step()
    return node, node.recorder.columns("/slave/state")["F_e"][:, 0]


def test_slave_yields_above_its_contact_force_limit_and_master_clamps() -> None:
    node, F = _forged_push()
    bare, F_bare = _forged_push("slave.max_force=1e6")  # the reflex off
    assert bare.yields == 0 and F_bare.max() > 80.0, F_bare.max()
    assert node.yields >= 1 and F.max() < 0.4 * F_bare.max(), (F.max(), F_bare.max())
    # the forged push goes on: the slave yields again each time (it never follows it for long)
    assert np.mean(F > node.safety.slave_force) < 0.3
    events = list(node.recorder.columns("/safety")["event"])
    assert events[0] == "yield" and "release" in events
    # the master clamps what it renders to [master] max_force
    m = StationNode("master", make_scenario(), send=lambda b: None, schedule="stamp", run_id=RUN)
    F_in = np.array([55.0])
    out = m._clamp_rendered(F_in, 0)
    assert out.tolist() == [20.0] and m.clamped_steps == 1
    assert m._clamp_rendered(np.array([-7.0]), 1).tolist() == [-7.0]


def test_clock_exchange_ignores_strangers_and_malformed_numbers() -> None:
    """The clock exchange after the handshake carries the run id: a stranger's ``start``
    or ``sync`` (no run id, or malformed numbers) is ignored, the genuine one taken."""
    import threading
    from collections import deque

    from teleop.channel.clock_sync import synchronise
    from teleop.common.wire.messages import encode_control

    class Pipe:
        def __init__(self) -> None:
            self.q: deque[bytes] = deque()

        def put(self, raw: bytes) -> None:
            self.q.append(raw)

        def recv(self) -> bytes | None:
            return self.q.popleft() if self.q else None

    up, down = Pipe(), Pipe()  # slave -> master, master -> slave
    # what a rogue injects first: a far-away start, a sync with junk, both without and with the run id
    down.put(encode_control("start", "master", start_ns=1))
    down.put(encode_control("start", "master", start_ns=2**62, run=RUN))
    up.put(encode_control("sync", "slave", offset_ns="x", uncertainty_ns=1, rtt_ns=1, exchanges=1, run=RUN))
    up.put(encode_control("sync", "slave", offset_ns=5, uncertainty_ns=1, rtt_ns=1, exchanges=1))
    out = {}
    th = threading.Thread(target=lambda: out.update(master=synchronise(
        "master", down.put, up.recv, lead_s=0.05, timeout_s=10, run_id=RUN)))
    th.start()
    slave = synchronise("slave", up.put, down.recv, exchanges=4, lead_s=0.05, timeout_s=10, run_id=RUN)
    th.join(10)
    assert out["master"].start_ns == slave.start_ns and abs(slave.start_ns - time.time_ns()) < 10**10
    assert out["master"].offset_ns == slave.offset_ns
