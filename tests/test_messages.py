"""Message validation rejects each kind of bad message; the link counts and never applies it."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from teleop.channel.delay import make_delay_model
from teleop.channel.link import Link
from teleop.channel.loss import make_loss_model
from teleop.common.errors import MessageError
from teleop.common.wire.messages import MessageCodec
from teleop.common.wire.ports import SCHEMA_VERSION

LIMITS = {"position": 1.0, "velocity": 5.0, "force": 100.0}


def codecs(dof: int = 2, extra: tuple[str, ...] = ()) -> tuple[MessageCodec, MessageCodec]:
    """(master-side codec, slave-side codec)."""
    m = MessageCodec(dof=dof, send_type="master_state", recv_type="slave_state", send_extra=extra, limits=LIMITS)
    s = MessageCodec(dof=dof, send_type="slave_state", recv_type="master_state", recv_extra=extra, limits=LIMITS)
    return m, s


def master_msg(seq: int = 0, t: float = 0.0, **over: object) -> dict:
    msg = {"v": SCHEMA_VERSION, "type": "master_state", "run": 0, "seq": seq, "step": seq, "t": t, "wall": 0,
           "x_m": [0.1, 0.2], "v_m": [0.0, 0.0], "F_h": [1.0, 2.0], "F_ed": [0.0, 0.0]}
    msg.update(over)
    return msg


def test_round_trip() -> None:
    m, s = codecs()
    raw = m.encode(seq=3, step=3, t=0.003, wall_ns=7, data={"x_m": np.array([0.1, 0.2]),
                                                           "v_m": [0, 0], "F_h": [1, 2], "F_ed": [0, 0]})
    msg = s.decode(raw)
    assert msg.seq == 3 and msg.t == 0.003 and msg.wall_ns == 7
    np.testing.assert_array_equal(msg.data["x_m"], [0.1, 0.2])
    assert msg.data["F_h"].dtype == float


@pytest.mark.parametrize(
    ("raw", "reason"),
    [
        (b"\xc1garbage", "decode"),
        (msgpack.packb([1, 2, 3]), "decode"),
        (msgpack.packb(master_msg(v=1)), "version"),
        (msgpack.packb(master_msg(v=True)), "version"),
        (msgpack.packb(master_msg(run=12345)), "run"),
        (msgpack.packb(master_msg(run=0.0)), "run"),
        (msgpack.packb(master_msg(t=1e300)), "envelope"),
        (msgpack.packb(master_msg(seq=2**64 - 1, step=2**64 - 1)), None),
        (msgpack.packb(master_msg(type="slave_state")), "type"),
        (msgpack.packb({k: v for k, v in master_msg().items() if k != "F_h"}), "fields"),
        (msgpack.packb(master_msg(extra=1.0)), "fields"),
        (msgpack.packb(master_msg(x_m=[0.1])), "shape"),
        (msgpack.packb(master_msg(x_m=[0.1, "a"])), "shape"),
        (msgpack.packb(master_msg(x_m=[0.1, True])), "shape"),
        (msgpack.packb(master_msg(x_m=0.1)), "shape"),
        (msgpack.packb(master_msg(v_m=[math.nan, 0.0])), "non_finite"),
        (msgpack.packb(master_msg(F_h=[math.inf, 0.0])), "non_finite"),
        (msgpack.packb(master_msg(x_m=[0.1, 1.5])), "bound"),
        (msgpack.packb(master_msg(F_ed=[-101.0, 0.0])), "bound"),
        (msgpack.packb(master_msg(seq=-1)), "envelope"),
        (msgpack.packb(master_msg(t=math.nan)), "envelope"),
        (msgpack.packb(master_msg(step=1.5)), "envelope"),
    ],
)
def test_each_bad_message_is_rejected(raw: bytes, reason: str) -> None:
    _, s = codecs()
    if reason is None:  # well-formed: the codec takes it (the link's sanity check does not)
        assert s.decode(raw).seq == 2**64 - 1
        return
    with pytest.raises(MessageError) as info:
        s.decode(raw)
    assert info.value.reason == reason


def test_scheme_fields_are_required_and_checked() -> None:
    _, s = codecs(extra=("E_in",))
    with pytest.raises(MessageError, match="missing"):
        s.decode(msgpack.packb(master_msg()))
    assert s.decode(msgpack.packb(master_msg(E_in=1.5))).data["E_in"] == 1.5
    with pytest.raises(MessageError) as info:
        s.decode(msgpack.packb(master_msg(E_in=math.nan)))
    assert info.value.reason == "non_finite"


def make_link(delay: dict, loss: dict | None = None, events: list | None = None) -> Link:
    _, s = codecs()
    return Link(s, make_delay_model(delay, seed=1), make_loss_model(loss or {"kind": "none"}, seed=1),
                schedule="stamp", on_event=None if events is None else events.append)


def test_link_rejects_counts_logs_and_never_delivers_bad_messages() -> None:
    events: list = []
    link = make_link({"kind": "constant", "d": 0.0}, events=events)
    link.ingest(msgpack.packb(master_msg(seq=0, x_m=[math.nan, 0.0])), 0)
    link.ingest(msgpack.packb(master_msg(seq=1, x_m=[5.0, 0.0])), 0)
    link.ingest(b"junk", 0)
    assert link.deliver(10**9) is None and link.latest is None
    assert link.stats.rejected == 3
    assert link.stats.rejected_by_reason == {"non_finite": 1, "bound": 1, "decode": 1}
    assert [e["event"] for e in events] == ["rejected"] * 3
    link.ingest(msgpack.packb(master_msg(seq=2)), 0)
    assert link.deliver(0).seq == 2


def test_duplicates_are_counted_not_applied() -> None:
    link = make_link({"kind": "constant", "d": 0.0})
    link.ingest(msgpack.packb(master_msg(seq=5, t=0.005)), 0)
    link.ingest(msgpack.packb(master_msg(seq=5, t=0.005, x_m=[0.9, 0.9])), 0)
    msg = link.deliver(10**9)
    assert msg.seq == 5 and list(msg.data["x_m"]) == [0.1, 0.2]
    assert link.stats.duplicate == 1


def test_delivery_at_scheduled_time_newest_wins() -> None:
    link = make_link({"kind": "constant", "d": 0.05})
    for k in range(10):  # sent every 1 ms
        link.ingest(msgpack.packb(master_msg(seq=k, t=k * 1e-3)), k * 10**6)
    assert link.deliver(49 * 10**6) is None  # first is due at 50 ms
    assert link.deliver(50 * 10**6).seq == 0
    msg = link.deliver(54 * 10**6)  # seq 1..4 due: newest delivered, 3 superseded
    assert msg.seq == 4 and link.stats.superseded == 3
    assert link.deliver(54 * 10**6) is None


def test_overtaken_packets_are_counted_and_dropped() -> None:
    link = make_link({"kind": "jitter", "base": 0.0, "spread": 0.05})
    for k in range(2000):
        link.ingest(msgpack.packb(master_msg(seq=k, t=k * 1e-3)), 0)
    delivered = []
    for now in range(0, 2100):  # poll every 1 ms
        m = link.deliver(now * 10**6)
        if m is not None:
            delivered.append(m.seq)
    assert delivered == sorted(delivered), "never goes back to an older state"
    st = link.stats
    assert st.overtaken > 0
    assert st.delivered + st.superseded + st.overtaken == 2000


def test_loss_model_drops_by_sequence_number() -> None:
    link = make_link({"kind": "constant", "d": 0.0}, {"kind": "bernoulli", "p": 0.2})
    for k in range(5000):
        link.ingest(msgpack.packb(master_msg(seq=k, t=k * 1e-3)), 0)
    assert 0.17 < link.stats.dropped / 5000 < 0.23
    assert link.pending == 5000 - link.stats.dropped
