"""Tests of teleop.common.runtime.mcaplog: real MCAP files written and read back."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _support import run_and_sigkill
from mcap.reader import make_reader
from teleop.common.errors import TeleopError
from teleop.common.runtime.mcaplog import (
    McapLog,
    McapLogError,
    UnknownTopicError,
    is_complete,
    read_arrays,
    read_messages,
    read_metadata,
    read_topic_arrays,
)

MS = 1_000_000  # [ns]

STATE_PROPS = {"t": "number", "x_s": "array", "v_s": "array", "F_e": "array", "contact": "boolean"}


def _state(i: int) -> dict[str, object]:
    """Slave-state payload of step i (1 kHz), numpy arrays as a station writes them."""
    t = i * 1e-3
    return {
        "t": t,
        "x_s": np.array([math.sin(t), 0.1 * t, -t]),
        "v_s": np.array([math.cos(t), 0.1, -1.0]),
        "F_e": np.array([100.0 * math.sin(3 * t), 0.0, 1e-9 * i]),
        "contact": bool(i % 3 == 0),
    }


def _write_states(path: Path, n: int, **kwargs: object) -> None:
    with McapLog(path, metadata={"station": {"role": "slave"}}, **kwargs) as log:  # type: ignore[arg-type]
        log.add_topic("/slave/state", STATE_PROPS)
        for i in range(n):
            log.write("/slave/state", i * MS, _state(i))


def _expected(i: int) -> dict[str, object]:
    """What reading back the payload of step i must give (JSON-decoded)."""
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in _state(i).items()}


# ------------------------------------------------------------------ round trip


def test_round_trip_of_every_payload_type(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    props = {
        "f": "number", "i": "integer", "s": "string", "b": "boolean", "lst": "array",
        "arr": "array", "f32": "number", "i64": "integer", "nb": "boolean", "nan": "number",
        "vec_inf": "array",
    }
    payload = {
        "f": 0.1 + 0.2, "i": -7, "s": "dröpped \"quoted\"", "b": False, "lst": [1.5, -2.25],
        "arr": np.array([1e-300, 2.0, 3.0]), "f32": np.float32(0.5), "i64": np.int64(2**40),
        "nb": np.bool_(True), "nan": float("nan"), "vec_inf": np.array([1.0, np.inf, -np.inf]),
    }
    with McapLog(path) as log:
        log.add_topic("/all", props)
        log.write("/all", 5 * MS, payload, publish_time_ns=4 * MS)
        log.write("/all", 6 * MS, {**payload, "nan": 1.0})
    msgs = list(read_messages(path))
    assert [m.topic for m in msgs] == ["/all", "/all"]
    first = msgs[0]
    assert (first.log_time_ns, first.publish_time_ns) == (5 * MS, 4 * MS)
    assert msgs[1].publish_time_ns == 6 * MS  # defaults to the log time
    assert first.data == {
        "f": 0.1 + 0.2, "i": -7, "s": "dröpped \"quoted\"", "b": False, "lst": [1.5, -2.25],
        "arr": [1e-300, 2.0, 3.0], "f32": 0.5, "i64": 2**40, "nb": True, "nan": None,
        "vec_inf": [1.0, None, None],
    }
    assert type(first.data["i64"]) is int and type(first.data["nb"]) is bool
    cols = read_topic_arrays(path, "/all")
    assert math.isnan(cols["nan"][0]) and cols["nan"][1] == 1.0
    assert np.isnan(cols["vec_inf"][0, 1:]).all()


def test_files_are_standard_mcap_with_json_schemas(tmp_path: Path) -> None:
    """The official reader reads the file; channels carry JSON schemas Foxglove uses."""
    path = tmp_path / "slave.mcap"
    _write_states(path, 50)
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "teleop"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 50
        (schema,) = summary.schemas.values()
        (channel,) = summary.channels.values()
        assert (schema.name, schema.encoding) == ("slave.state", "jsonschema")
        assert (channel.topic, channel.message_encoding) == ("/slave/state", "json")
        assert json.loads(schema.data) == {
            "type": "object",
            "properties": {
                "t": {"type": "number"},
                "x_s": {"type": "array", "items": {"type": "number"}},
                "v_s": {"type": "array", "items": {"type": "number"}},
                "F_e": {"type": "array", "items": {"type": "number"}},
                "contact": {"type": "boolean"},
            },
            "required": ["t", "x_s", "v_s", "F_e", "contact"],
            "additionalProperties": False,
        }
        decoded = [json.loads(m.data) for _, _, m in reader.iter_messages()]
    assert decoded == [_expected(i) for i in range(50)]


def test_topics_filter_and_write_order(tmp_path: Path) -> None:
    path = tmp_path / "two.mcap"
    with McapLog(path) as log:
        log.add_topic("/a", {"k": "integer"})
        log.add_topic("/b", {"k": "integer"})
        for k in range(10):
            log.write("/a" if k % 2 else "/b", k * MS, {"k": k})
    assert [m.data["k"] for m in read_messages(path, ["/a"])] == [1, 3, 5, 7, 9]
    assert [m.data["k"] for m in read_messages(path, topics={"/b"})] == [0, 2, 4, 6, 8]
    assert [m.data["k"] for m in read_messages(path)] == list(range(10))
    assert list(read_messages(path, [])) == []


def test_read_topic_arrays_shapes_and_dtypes(tmp_path: Path) -> None:
    path = tmp_path / "arrays.mcap"
    with McapLog(path) as log:
        log.add_topic("/slave/state", STATE_PROPS)
        log.add_topic("/channel/rx", {"t": "number", "seq": "integer", "event": "string"})
        log.add_topic("/never", {"t": "number", "x": "array"})
        for i in range(40):
            log.write("/slave/state", i * MS, _state(i))
            if i % 4 == 0:
                log.write("/channel/rx", i * MS, {"t": i * 1e-3, "seq": i, "event": "delivered"})
    cols = read_topic_arrays(path, "/slave/state")
    assert set(cols) == {"log_time", *STATE_PROPS}
    assert cols["log_time"].shape == (40,) and cols["log_time"].dtype == np.float64
    np.testing.assert_allclose(cols["log_time"], np.arange(40) * 1e-3)
    assert cols["x_s"].shape == (40, 3) and cols["x_s"].dtype == np.float64
    np.testing.assert_array_equal(cols["x_s"][7], _state(7)["x_s"])
    assert cols["contact"].dtype == bool and cols["contact"].sum() == 14
    rx = read_topic_arrays(path, "/channel/rx")
    assert rx["seq"].dtype == np.int64 and rx["seq"].tolist() == list(range(0, 40, 4))
    assert (rx["event"] == "delivered").all()
    never = read_topic_arrays(path, "/never")
    assert never["log_time"].shape == (0,) and never["x"].shape == (0, 0)
    both = read_arrays(path, ["/channel/rx", "/absent"])
    assert set(both) == {"/channel/rx"}
    with pytest.raises(KeyError, match="/absent"):
        read_topic_arrays(path, "/absent")


def test_metadata_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "meta.mcap"
    scenario = {"name": "fig4.4", "toml": "[channel]\ndelay = 'variable'\n"}
    with McapLog(path, metadata={"scenario": scenario}) as log:
        log.add_metadata("station", {"role": "master", "dof": "3", "wall_x": "0.1"})
        log.add_topic("/x", {"t": "number"})
        log.write("/x", 0, {"t": 0.0})
        log.add_metadata("versions", {"python": sys.version.split()[0], "teleop": "0.1.0"})
    meta = read_metadata(path)
    assert meta == {
        "scenario": scenario,
        "station": {"role": "master", "dof": "3", "wall_x": "0.1"},
        "versions": {"python": sys.version.split()[0], "teleop": "0.1.0"},
    }


def test_is_complete(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    log = McapLog(path, flush_interval_s=None)
    log.add_topic("/x", {"t": "number"})
    log.write("/x", 0, {"t": 0.0})
    log.flush()
    assert not is_complete(path)  # open: chunk written, no footer yet
    log.close()
    log.close()  # idempotent
    assert is_complete(path)
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:-1])
    assert not is_complete(tmp_path / "cut.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert not is_complete(tmp_path / "empty.mcap")


# ------------------------------------------------------------------ errors


def test_write_errors_name_what_is_wrong(tmp_path: Path) -> None:
    log = McapLog(tmp_path / "e.mcap")
    log.add_topic("/x", {"t": "number", "v": "array"})
    with pytest.raises(KeyError, match="/nope") as info:
        log.write("/nope", 0, {"t": 0.0})
    assert isinstance(info.value, UnknownTopicError) and info.value.known == ("/x",)
    with pytest.raises(McapLogError, match=r"missing \['v'\], extra \['w'\]"):
        log.write("/x", 0, {"t": 0.0, "w": [1.0]})
    with pytest.raises(McapLogError, match="log_time_ns must be an int"):
        log.write("/x", 1.5, {"t": 0.0, "v": [1.0]})  # type: ignore[arg-type]
    with pytest.raises(McapLogError, match=r"log_time_ns must be in \[0"):
        log.write("/x", -1, {"t": 0.0, "v": [1.0]})
    with pytest.raises(McapLogError, match="(cannot log a value of type|not JSON serializable:) object"):
        log.write("/x", 0, {"t": 0.0, "v": object()})
    with pytest.raises(McapLogError, match="unknown type 'float'"):
        log.add_topic("/y", {"t": "float"})
    with pytest.raises(McapLogError, match="already added"):
        log.add_topic("/x", {"t": "number"})
    log.add_topic("/x", {"t": "number", "v": "array"})  # same definition: no-op
    with pytest.raises(McapLogError, match="'dof'"):
        log.add_metadata("station", {"dof": 3})  # type: ignore[dict-item]
    log.write("/x", np.int64(7), {"t": 0.0, "v": [1.0]})  # numpy ints are fine
    log.close()
    with pytest.raises(McapLogError, match="closed"):
        log.write("/x", 0, {"t": 0.0, "v": [1.0]})
    assert [m.log_time_ns for m in read_messages(tmp_path / "e.mcap")] == [7]
    assert issubclass(McapLogError, TeleopError)


def test_reading_a_file_that_is_not_mcap(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"definitely not an mcap file")
    with pytest.raises(McapLogError, match="not an MCAP file"):
        list(read_messages(path))
    with pytest.raises(McapLogError, match="not an MCAP file"):
        read_metadata(path)


# ------------------------------------------------------------------ crash safety


def _chunk_ends(path: Path) -> list[tuple[int, int]]:
    """(end offset [bytes], log time of its last message [ns]) of every chunk."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [(c.chunk_start_offset + c.chunk_length, c.message_end_time) for c in summary.chunk_indexes]


def test_truncated_copies_read_up_to_the_last_complete_chunk(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    n = 2000
    _write_states(full, n, chunk_size=8 * 1024, flush_interval_s=None)
    data = full.read_bytes()
    chunks = _chunk_ends(full)
    assert len(chunks) > 10
    expected = [_expected(i) for i in range(n)]
    cut_path = tmp_path / "cut.mcap"
    # every chunk boundary and its neighbours, a coarse sweep, the last byte
    cuts = sorted({c + d for c, _ in chunks for d in (-1, 0, 1)} | {*range(0, len(data), 4999)}
                  | {len(data) - 1})
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        got = [m.data for m in read_messages(cut_path)]
        ends = [t for end, t in chunks if end <= cut]
        want = ends[-1] // MS + 1 if ends else 0  # messages at t = i ms
        assert len(got) == want, f"cut at {cut} of {len(data)} bytes"
        assert got == expected[:want]
        if cut > 200:
            assert read_metadata(cut_path) == {"station": {"role": "slave"}}
        assert not is_complete(cut_path)
    # The file minus its tail (summary and footer gone) still has every message ...
    cut_path.write_bytes(data[: chunks[-1][0] + 10])
    assert len(list(read_messages(cut_path))) == n
    # ... and a cut inside the last data chunk loses less than a second of data.
    cut_path.write_bytes(data[: (chunks[-2][0] + chunks[-1][0]) // 2])
    got_msgs = list(read_messages(cut_path))
    assert 0 < (n - 1) * MS - got_msgs[-1].log_time_ns < 1_000_000_000
    cols = read_topic_arrays(cut_path, "/slave/state")
    assert cols["x_s"].shape == (len(got_msgs), 3)


def test_finished_chunks_reach_the_os_while_the_log_is_open(tmp_path: Path) -> None:
    """Each chunk boundary (size, timer or flush()) pushes the bytes out of the process:
    another reader of the open file sees every message of the finished chunks."""
    path = tmp_path / "open.mcap"
    log = McapLog(path, chunk_size=4096, flush_interval_s=0.2,
                  metadata={"station": {"role": "master"}})
    log.add_topic("/slave/state", STATE_PROPS)
    assert read_metadata(path) == {"station": {"role": "master"}}  # before any chunk
    for i in range(3):
        log.write("/slave/state", i * MS, _state(i))
    assert list(read_messages(path)) == []  # chunk still open, nothing lost so far
    time.sleep(0.25)
    log.write("/slave/state", 3 * MS, _state(3))  # the timer finishes the chunk
    assert [m.data for m in read_messages(path)] == [_expected(i) for i in range(4)]
    i = 4
    while len(list(read_messages(path))) == 4:  # size: ~200 B each, 4 KiB chunks
        log.write("/slave/state", i * MS, _state(i))
        i += 1
        assert i < 100, "no chunk finished by size"
    assert len(list(read_messages(path))) == i
    log.write("/slave/state", i * MS, _state(i))
    log.flush()
    assert len(list(read_messages(path))) == i + 1
    log.close()


_CHILD = """
import sys, time
from teleop.common.runtime.mcaplog import McapLog
log = McapLog(sys.argv[1], chunk_size=1 << 20, flush_interval_s=0.5,
              metadata={"station": {"role": "slave"}})
log.add_topic("/slave/state", {"t": "number", "seq": "integer", "x_s": "array"})
print("ready", flush=True)
seq = 0
while True:
    now = time.time_ns()
    log.write("/slave/state", now, {"t": now * 1e-9, "seq": seq, "x_s": [0.001 * seq, 0.0]})
    seq += 1
    time.sleep(0.001)
"""


def test_sigkilled_writer_loses_under_one_second(tmp_path: Path) -> None:
    """A process writing at ~1 kHz, SIGKILLed after 1.5 s: its file reads up to its last
    finished chunk. The chunk size (1 MiB) is never reached, so only the 0.5 s timer
    can have finished chunks."""
    path = tmp_path / "killed.mcap"
    killed_ns = run_and_sigkill(_CHILD, path, 1.5)
    assert not is_complete(path)
    assert read_metadata(path) == {"station": {"role": "slave"}}
    msgs = list(read_messages(path))
    assert [m.data["seq"] for m in msgs] == list(range(len(msgs)))  # a clean prefix
    first, last = msgs[0].log_time_ns, msgs[-1].log_time_ns
    assert last - first >= 0.9e9, "the timer should have finished 2 chunks in 1.5 s"
    assert killed_ns - last < 1e9, f"lost {(killed_ns - last) * 1e-9:.3f} s of data"


# ------------------------------------------------------------------ determinism, cost


def test_identical_writes_give_identical_bytes(tmp_path: Path) -> None:
    for name in ("a", "b"):
        _write_states(tmp_path / f"{name}.mcap", 2500, chunk_size=4096, flush_interval_s=None)
    a, b = (tmp_path / "a.mcap").read_bytes(), (tmp_path / "b.mcap").read_bytes()
    assert a == b
    with open(tmp_path / "a.mcap", "rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) > 10  # type: ignore[union-attr]
    # and the comparison is not vacuous: one changed value changes the bytes
    with McapLog(tmp_path / "c.mcap", metadata={"station": {"role": "slave"}},
                 chunk_size=4096, flush_interval_s=None) as log:
        log.add_topic("/slave/state", STATE_PROPS)
        for i in range(2500):
            log.write("/slave/state", i * MS, _state(i) if i != 1234 else _state(1235))
    assert (tmp_path / "c.mcap").read_bytes() != a


def test_5000_writes_are_cheap(tmp_path: Path) -> None:
    """Loose sanity bound (not a benchmark): a 1 kHz loop writes ~5000 messages/s."""
    payloads = [_state(i) for i in range(5000)]
    with McapLog(tmp_path / "speed.mcap") as log:
        log.add_topic("/slave/state", STATE_PROPS)
        start = time.perf_counter()
        for i, payload in enumerate(payloads):
            log.write("/slave/state", i * MS, payload)
        elapsed = time.perf_counter() - start
    assert elapsed < 0.5, f"5000 writes took {elapsed:.3f} s"
