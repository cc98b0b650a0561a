"""Tests of the Foxglove live view and live input (common/runtime/live.py): a real
WebSocket client (the ``websockets`` package) against ``teleop demo --live``: server
info, advertisements with the MCAP log's schemas, subscribed messages equal to the log
of the same run; a client that drives the master and goes away."""

from __future__ import annotations

import asyncio
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk (a dependency)")
websockets = pytest.importorskip("websockets", reason="the test extra")

from teleop.common.runtime.live import COMMAND_TOPIC, LiveCommand, LiveReference, parse_address  # noqa: E402
from teleop.common.runtime.mcaplog import read_messages, read_topic_arrays  # noqa: E402

#: foxglove-sdk 0.30 speaks the Foxglove WebSocket protocol under the name
#: "foxglove.sdk.v1"; earlier servers and clients call it "foxglove.websocket.v1"
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


def _free_port() -> int:
    from teleop.demo import free_port

    return free_port()


def _demo(out: Path, port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "teleop", "demo", "--live", f"127.0.0.1:{port}",
                             "--out", str(out), "--no-plot", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


async def _connect(port: int, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while True:
        try:
            return await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                            max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


async def _watch(port: int, topics: set[str]) -> dict:
    """Connects, subscribes to ``topics`` and collects messages until the server goes."""
    ws = await _connect(port)
    got: dict = {"subprotocol": ws.subprotocol, "advertised": {}, "messages": {t: [] for t in topics}}
    subs: dict[int, str] = {}
    try:
        async for m in ws:
            if isinstance(m, str):
                j = json.loads(m)
                if j["op"] == "serverInfo":
                    got["serverInfo"] = j
                elif j["op"] == "advertise":
                    new = []
                    for c in j["channels"]:
                        got["advertised"][c["topic"]] = c
                        if c["topic"] in topics:
                            subs[c["id"]] = c["topic"]
                            new.append({"id": c["id"], "channelId": c["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif m[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                _, sid, log_time = struct.unpack_from("<BIQ", m)
                got["messages"][subs[sid]].append((log_time, m[13:]))
    except websockets.ConnectionClosed:
        pass
    return got


def _schema(path: Path, topic: str) -> dict:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    ch = next(c for c in summary.channels.values() if c.topic == topic)
    return json.loads(summary.schemas[ch.schema_id].data)


def test_demo_live_view_serves_the_logged_topics(tmp_path) -> None:
    port = _free_port()
    proc = _demo(tmp_path, port, "--duration", "2")

    async def both():
        return await asyncio.gather(_watch(port, {"/master/state", "/scene"}), _watch(port + 1, {"/slave/state"}))

    try:
        master, slave = asyncio.run(asyncio.wait_for(both(), 120))
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert f"master ws://127.0.0.1:{port}, slave ws://127.0.0.1:{port + 1}" in out
    assert master["subprotocol"] in SUBPROTOCOLS
    assert master["serverInfo"]["name"] == "teleop master" and slave["serverInfo"]["name"] == "teleop slave"
    for got, topic, role in ((master, "/master/state", "master"), (slave, "/slave/state", "slave")):
        adv = got["advertised"][topic]
        assert adv["encoding"] == "json" and adv["schemaEncoding"] == "jsonschema"
        assert json.loads(adv["schema"]) == _schema(tmp_path / f"{role}.mcap", topic)
        logged = {m.data["seq"]: (m.log_time_ns, m.data) for m in read_messages(tmp_path / f"{role}.mcap", [topic])}
        live = got["messages"][topic]
        assert len(live) > 50, f"{role}: {len(live)} live messages"
        for log_time, data in live:
            rec = json.loads(data)
            assert logged[rec["seq"]] == (log_time, rec), f"{role} seq {rec['seq']}"
    assert "/channel/rx" in master["advertised"] and "/scheme" in master["advertised"]
    assert master["advertised"]["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert master["messages"]["/scene"], "no scene update"
    report = json.loads((tmp_path / "master.json").read_text())
    assert report["live"]["published"] > 100 and report["live"]["dropped"] >= 0
    t = [json.loads(d)["t"] for _, d in master["messages"]["/master/state"]]
    assert min(np.diff(t)) >= 1.0 / 100 - 1e-9  # at most LIVE_RATE records per second and topic


async def _drive(port: int, speed: float, drive_s: float) -> dict:
    """Watches /master/state; from t = 0.5 s publishes a velocity command on axis 0 for
    ``drive_s`` seconds, then disconnects. Returns the run time of the last command."""
    ws = await _connect(port)
    sub = None
    advertised = False
    last_cmd_t = None
    async for m in ws:
        if isinstance(m, str):
            j = json.loads(m)
            if j["op"] == "serverInfo":
                assert "clientPublish" in j["capabilities"]
                await ws.send(json.dumps({"op": "advertise", "channels": [
                    {"id": 7, "topic": COMMAND_TOPIC, "encoding": "json", "schemaName": "teleop.OperatorCommand"}]}))
                advertised = True
            elif j["op"] == "advertise":
                for c in j["channels"]:
                    if c["topic"] == "/master/state":
                        sub = c["id"]
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": sub}]}))
        elif m[0] == 0x01 and advertised:
            t = json.loads(m[13:])["t"]
            if t >= 0.5:
                await ws.send(b"\x01" + struct.pack("<I", 7) + json.dumps({"velocity": [speed, 0.0, 0.0]}).encode())
                last_cmd_t = t
            if t >= 0.5 + drive_s:
                break
    await ws.close()  # the client goes away
    return {"last_cmd_t": last_cmd_t}


def test_live_input_drives_the_master_and_holds_when_the_client_goes(tmp_path) -> None:
    port = _free_port()
    proc = _demo(tmp_path, port, "--duration", "4", "--set", 'master.operator.source="live"',
                 "--set", "limits.velocity=0.08")
    try:
        got = asyncio.run(asyncio.wait_for(_drive(port, 0.2, 1.0), 120))
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    m = read_topic_arrays(tmp_path / "master.mcap", "/master/state")
    t, x_ref, x_m = m["t"], m["x_ref"][:, 0], m["x_m"][:, 0]
    assert x_ref[t < 0.5].max() == 0.0  # no command yet: the master holds at rest
    t_end = got["last_cmd_t"]
    moving = (t > 0.7) & (t < t_end - 0.1)
    slope = np.polyfit(t[moving], x_ref[moving], 1)[0]
    assert 0.06 < slope <= 0.08 + 1e-9, slope  # commanded 0.2 m/s, bounded by limits.velocity
    # gone: holds still (before the 0.5 s command timeout: the disconnect itself clears it)
    held = t > t_end + 0.35
    assert x_ref[held].max() - x_ref[held].min() < 1e-9
    assert x_ref[held][0] > 0.04
    assert abs(x_m[-1] - x_ref[-1]) < 0.01  # the master followed the command
    report = json.loads((tmp_path / "master.json").read_text())
    assert report["live"]["commands"] > 10


def test_live_reference_bounds_and_hold() -> None:
    cmd = LiveCommand(2)
    ref = LiveReference(cmd, 2, position_limit=0.1, velocity_limit=1.0)
    assert ref.axis(0.0, 0) == (0.0, 0.0)
    cmd.put(b'{"position": [5.0, -0.05]}')  # beyond the position limit: clamped to 0.1
    for i in range(1, 400):
        ref.axis(i * 1e-3, 0)
    x0, v0 = ref.axis(0.399, 0)
    assert x0 == pytest.approx(0.1) and abs(ref.axis(0.399, 1)[0] + 0.05) < 1e-12
    cmd.put(b'{"linear": {"x": 3.0, "y": 0.0, "z": 0.0}}')  # a Teleop panel's Twist, over the limit
    x1, v1 = ref.axis(0.5, 0)
    assert v1 <= 1.0 + 1e-12
    cmd.put(b"not json")
    cmd.put(b'{"velocity": ["nan"]}')
    assert cmd.rejected == 2
    cmd.clear()  # the client went away
    a = ref.axis(0.6, 0)
    b = ref.axis(0.7, 0)
    assert a[0] == b[0] and b[1] == 0.0


def test_parse_address() -> None:
    from teleop.common.errors import ConfigError

    assert parse_address("8765") == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    for bad in ("x", "70000", "h:-1"):
        with pytest.raises(ConfigError, match="--live"):
            parse_address(bad)


def test_layout_plots_fields_that_the_stations_publish() -> None:
    from teleop.common.runtime.recorder import STATE_TOPICS

    import teleop.channel.schemes.llewellyn as llw
    import teleop.channel.schemes.tdp as tdp

    scheme_fields = {f for mod in (llw, tdp) for obj in vars(mod).values()
                     for f in getattr(obj, "internal_fields", ()) if isinstance(obj, type)}
    layout = json.loads((Path(__file__).parents[1] / "deploy" / "foxglove" / "teleop.json").read_text())
    panels = layout["configById"]
    paths = [p["value"] for cfg in panels.values() for p in cfg.get("paths", [])]
    assert len(paths) >= 10
    for path in paths:
        topic, _, field = path.partition(".")
        field = field.split("[")[0]
        known = scheme_fields if topic == "/scheme" else set(STATE_TOPICS[topic])
        assert field in known, path
    assert panels["3D!scene"]["topics"]["/scene"]["visible"]
    assert panels["Teleop!input"]["topic"] == COMMAND_TOPIC


def test_live_operator_needs_live(tmp_path, capsys) -> None:
    from teleop.cli import main

    rc = main(["master", "--out", str(tmp_path), "--set", 'master.operator.source="live"'])
    assert rc == 2 and "master.operator.source" in capsys.readouterr().err
    rc = main(["master", "--out", str(tmp_path), "--set", 'master.operator.source="joystick"'])
    assert rc == 2 and "master.operator.source" in capsys.readouterr().err
    assert not (tmp_path / "master.mcap").exists()
