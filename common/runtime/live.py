"""Live view and live input: a Foxglove WebSocket server beside the MCAP log.

``teleop master|slave|demo --live [HOST:]PORT`` gives each station a
:class:`LiveSink`: a Foxglove WebSocket server (the ``foxglove-sdk`` package,
protocol ``foxglove.websocket.v1``) on ``HOST:PORT`` (loopback by default) that
publishes the topics of the station's MCAP log, with the same JSON schemas
(:data:`teleop.common.runtime.mcaplog.FIELD_TYPES`) and the same payloads, plus a 3-D
scene on ``/scene`` (``foxglove.SceneUpdate``): the station's position (ideal
stations: a sphere at ``x``) and the wall as a slab; for arm stations the frames of the
arm's bodies on ``/tf`` (``foxglove.FrameTransforms``) and the contact slab.

It never blocks the control loop: the recorder hands each record to
:meth:`LiveSink.write` on the logging path, which keeps at most ``rate`` records per
second and topic (:data:`LIVE_RATE`; watchdog events all), encodes them (orjson, a
few us) only while a client subscribes to the topic and puts them in a bounded queue;
a thread of its own wakes every :data:`BATCH_PERIOD_S` and logs what is queued to
the server (few wake-ups: the thread shares the interpreter lock with the loop). A
full queue drops the record and counts it (:attr:`LiveSink.dropped`); the server
drops the oldest message of a slow client too.

Live input (``[master.operator] source = "live"``): the server then has the
client-publish capability, and a client may advertise :data:`COMMAND_TOPIC` (JSON)
and publish ``{"velocity": [vx, vy, vz]}`` or ``{"position": [x, y, z]}`` [m/s, m]
(also a Foxglove Teleop panel's ``geometry_msgs/Twist``, ``{"linear": {"x": ..}}``,
as a velocity). :class:`LiveCommand` keeps the latest; the master's operator reference
(:class:`LiveReference`, set on the master station) follows it within the scenario's
safety envelope (``[limits] workspace`` and ``velocity``, derived when 0) and holds
still when the client goes away or falls silent.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import orjson
from teleop.common.errors import ConfigError
from teleop.common.runtime.mcaplog import FIELD_TYPES

__all__ = ["COMMAND_TOPIC", "LiveCommand", "LiveSink", "parse_address", "topic_schema"]

log = logging.getLogger("teleop.live")

#: the topic a client publishes operator commands on
COMMAND_TOPIC = "/master/operator_command"
#: scene updates per second
SCENE_RATE = 20.0
#: records per second and topic at most (a view needs no more; the log keeps them all)
LIVE_RATE = 100.0
#: the server thread wakes this often and publishes what is queued [s]
BATCH_PERIOD_S = 0.01
#: a velocity command older than this is taken as zero [s]
COMMAND_TIMEOUT_S = 0.5


def parse_address(value: str, key: str = "--live") -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); the host defaults to loopback.

    Raises:
        ConfigError: not a port in 0..65535 (0: any free port).
    """
    host, _, port = value.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(key, f"expected [HOST:]PORT, got {value!r}") from None
    if not 0 <= p <= 65535:
        raise ConfigError(key, f"port must be in 0..65535, got {p}")
    return host or "127.0.0.1", p


def topic_schema(properties: Mapping[str, str]) -> dict[str, Any]:
    """The JSON schema of a topic, as :meth:`McapLog.add_topic` writes it."""
    return {"type": "object", "properties": {n: FIELD_TYPES[k] for n, k in properties.items()},
            "required": list(properties), "additionalProperties": False}


class LiveCommand:
    """The latest operator command a client published (thread-safe).

    Attributes:
        received: commands accepted; ``rejected``: malformed ones.
    """

    def __init__(self, dof: int) -> None:
        self.dof = dof
        self._lock = threading.Lock()
        self._cmd: tuple[str, tuple[float, ...], float] | None = None
        self.received = 0
        self.rejected = 0

    def put(self, data: bytes) -> None:
        """Parses one JSON message; a malformed one is counted and ignored."""
        try:
            msg = json.loads(data)
            if "linear" in msg:  # geometry_msgs/Twist from a Teleop panel
                lin = msg["linear"]
                kind, vec = "velocity", [lin.get("x", 0.0), lin.get("y", 0.0), lin.get("z", 0.0)]
            else:
                kind = "velocity" if "velocity" in msg else "position"
                vec = msg[kind]
            vals = tuple(float(v) for v in vec)[: self.dof]
            if len(vals) < self.dof:
                vals = vals + (0.0,) * (self.dof - len(vals))
            if not all(math.isfinite(v) for v in vals):
                raise ValueError("non-finite")
        except (ValueError, TypeError, KeyError, AttributeError):
            self.rejected += 1
            return
        with self._lock:
            self._cmd = (kind, vals, time.monotonic())
            self.received += 1

    def clear(self) -> None:
        """The client went away: no command (the reference holds)."""
        with self._lock:
            self._cmd = None

    def get(self) -> tuple[str, tuple[float, ...], float] | None:
        """(kind, vector, age [s]) of the latest command, or None."""
        with self._lock:
            c = self._cmd
        return None if c is None else (c[0], c[1], time.monotonic() - c[2])


class _Listener:
    """foxglove ServerListener: subscriptions and client-published commands."""

    def __init__(self, command: LiveCommand | None) -> None:
        self.command = command
        self._channels: dict[tuple[int, int], str] = {}

    def on_subscribe(self, client: Any, channel: Any) -> None:
        log.info("live: client %s subscribed to %s", client.id, channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        pass

    def on_client_advertise(self, client: Any, channel: Any) -> None:
        self._channels[(client.id, channel.id)] = channel.topic

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
        if self._channels.pop((client.id, client_channel_id), None) == COMMAND_TOPIC and self.command:
            self.command.clear()

    def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
        if self.command is not None and self._channels.get((client.id, client_channel_id)) == COMMAND_TOPIC:
            self.command.put(data)

    def on_connection_graph_subscribe(self) -> None:
        pass

    def on_connection_graph_unsubscribe(self) -> None:
        pass


class LiveSink:
    """A Foxglove WebSocket server publishing one station's records.

    Args:
        role: ``"master"`` or ``"slave"``.
        address: (host, port); port 0 takes a free one (:attr:`port`).
        wall: (axis, x_e) of the wall, or None.
        frames: for arm stations, a function returning the arm's body frames now:
            (names, positions (n, 3), quaternions (n, 4) w-first) in the world.
        slab_origin: world position of the task frame's origin (arm stations).
        command: with live input, where client commands go.
        queue_size: records waiting for the server thread before drops.
        rate: records per second and topic at most (0: all).
    """

    def __init__(self, role: str, address: tuple[str, int], *, wall: tuple[int, float] | None = None,
                 frames: Callable[[], tuple[Sequence[str], Any, Any]] | None = None,
                 slab_origin: Sequence[float] | None = None, command: LiveCommand | None = None,
                 queue_size: int = 4096, rate: float = LIVE_RATE) -> None:
        import foxglove
        from foxglove.websocket import Capability

        self.role = role
        self.wall = wall
        self.frames = frames
        self.slab_origin = tuple(slab_origin) if slab_origin is not None else (0.0, 0.0, 0.0)
        self.command = command
        self.dropped = 0
        self.published = 0
        self._closed = False
        self._period_ns = int(1e9 / rate) if rate > 0 else 0
        self._next_ns: dict[str, int] = {}
        self._context = foxglove.Context()
        self._channels: dict[str, Any] = {}
        self._state_topic = f"/{role}/state"
        self._x_key = "x_m" if role == "master" else "x_s"
        self._next_scene_ns = 0
        self._scene_period_ns = int(1e9 / SCENE_RATE)
        self._queue: queue.Queue[tuple[str, int, Any] | None] = queue.Queue(maxsize=queue_size)
        caps = [Capability.ClientPublish] if command is not None else []
        self._listener = _Listener(command)
        self.server = foxglove.start_server(name=f"teleop {role}", host=address[0], port=address[1],
                                            capabilities=caps, server_listener=self._listener,
                                            supported_encodings=["json"], context=self._context)
        self.host = address[0]
        self._scene = foxglove.channels.SceneUpdateChannel("/scene", context=self._context)
        self._tf = (foxglove.channels.FrameTransformsChannel("/tf", context=self._context)
                    if frames is not None else None)
        self._thread = threading.Thread(target=self._run, name=f"teleop-live-{role}", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def __repr__(self) -> str:
        return f"LiveSink({self.role}, {self.url}, published={self.published}, dropped={self.dropped})"

    def add_topics(self, topics: Mapping[str, Mapping[str, str]]) -> None:
        """Declares the log's topics (same schema names and JSON schemas as the MCAP log)."""
        import foxglove

        for topic, props in topics.items():
            if topic in self._channels:
                continue
            schema = foxglove.Schema(name=topic.strip("/").replace("/", ".") or topic, encoding="jsonschema",
                                     data=json.dumps(topic_schema(props), separators=(",", ":")).encode())
            self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                     context=self._context)

    # -- the control thread ----------------------------------------------------------
    def write(self, topic: str, log_time_ns: int, payload: Mapping[str, Any]) -> None:
        """Hands one record over (control thread): never blocks, drops when full."""
        ch = self._channels.get(topic)
        if ch is not None and log_time_ns >= self._next_ns.get(topic, 0) and ch.has_sinks():
            if topic != "/watchdog":
                self._next_ns[topic] = log_time_ns + self._period_ns
            self._put((topic, log_time_ns, orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)))
        if topic == self._state_topic and log_time_ns >= self._next_scene_ns:
            self._next_scene_ns = log_time_ns + self._scene_period_ns
            if self._scene.has_sinks() or (self._tf is not None and self._tf.has_sinks()):
                snap = self.frames() if self.frames is not None else None
                x = payload.get(self._x_key)
                self._put(("/scene", log_time_ns, (None if x is None else [float(v) for v in x], snap)))

    def _put(self, item: tuple[str, int, Any]) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    # -- the server thread -----------------------------------------------------------
    def _run(self) -> None:
        while True:
            time.sleep(BATCH_PERIOD_S)
            while True:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    return
                self._publish(item)

    def _publish(self, item: tuple[str, int, Any]) -> None:
        topic, t_ns, data = item
        try:
            if topic == "/scene":
                self._publish_scene(t_ns, *data)
            else:
                self._channels[topic].log(data, log_time=t_ns)
            self.published += 1
        except Exception:  # noqa: BLE001 - the live view must not take the station down
            log.exception("live: publishing %s", topic)

    def _publish_scene(self, t_ns: int, x: list[float] | None, snap: Any) -> None:
        from foxglove.messages import (
            Color,
            CubePrimitive,
            FrameTransform,
            FrameTransforms,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            Timestamp,
            Vector3,
        )

        stamp = Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)
        ident = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        entities = []
        if snap is None and x is not None:
            p = (list(x) + [0.0, 0.0, 0.0])[:3]
            color = Color(r=0.2, g=0.5, b=1.0, a=1.0) if self.role == "master" else Color(r=1.0, g=0.5, b=0.1, a=1.0)
            entities.append(SceneEntity(timestamp=stamp, frame_id="world", id=f"{self.role}", spheres=[
                SpherePrimitive(pose=Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=ident),
                                size=Vector3(x=0.02, y=0.02, z=0.02), color=color)]))
        if self.wall is not None:
            axis, x_e = self.wall
            c = list(self.slab_origin)
            c[axis] += x_e + 0.005
            size = [0.3, 0.3, 0.3]
            size[axis] = 0.01
            entities.append(SceneEntity(timestamp=stamp, frame_id="world", id="wall", cubes=[
                CubePrimitive(pose=Pose(position=Vector3(x=c[0], y=c[1], z=c[2]), orientation=ident),
                              size=Vector3(x=size[0], y=size[1], z=size[2]),
                              color=Color(r=0.6, g=0.6, b=0.6, a=0.6))]))
        self._scene.log(SceneUpdate(entities=entities), log_time=t_ns)
        if snap is not None and self._tf is not None:
            names, pos, quat = snap
            tfs = [FrameTransform(timestamp=stamp, parent_frame_id="world", child_frame_id=str(n),
                                  translation=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                  rotation=Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3])))
                   for n, p, q in zip(names, pos, quat, strict=True)]
            self._tf.log(FrameTransforms(transforms=tfs), log_time=t_ns)

    def close(self) -> None:
        """Stops the thread (after the queued records) and the server (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._thread.is_alive():
            try:
                self._queue.put(None, timeout=2.0)
            except queue.Full:
                pass
            self._thread.join(timeout=5.0)
        self.server.stop()


class LiveReference:
    """The operator's reference from live commands (``[master.operator] source = "live"``).

    Same interface as the scripted references (:mod:`teleop.master.operator`):
    ``axis(t, k)`` -> (x_r, x_r') of axis k at time t, t non-decreasing. A velocity
    command is integrated; a position command is approached at the velocity limit. The
    reference stays within the safety envelope (|x_r| <= workspace per axis, |x_r'| <=
    velocity) and holds still without a command (no client, or none for
    :data:`COMMAND_TIMEOUT_S`).

    Args:
        command: where the client's commands arrive.
        dof: axes.
        position_limit: the workspace half-width [m]; ``velocity_limit``: the speed limit [m/s].
    """

    def __init__(self, command: LiveCommand, dof: int, position_limit: float, velocity_limit: float) -> None:
        self.command = command
        self.dof = dof
        self.p_max, self.v_max = float(position_limit), float(velocity_limit)
        self._t: float | None = None
        self._prev: tuple[float, list[float], list[float]] | None = None
        self.x = [0.0] * dof
        self.v = [0.0] * dof

    def __repr__(self) -> str:
        return f"LiveReference(dof={self.dof}, |x| <= {self.p_max} m, |v| <= {self.v_max} m/s)"

    def axis(self, t: float, k: int) -> tuple[float, float]:
        if self._t is None:
            self._t = t
        if t > self._t:
            self._prev = (self._t, list(self.x), list(self.v))
            self._advance(t - self._t)
            self._t = t
        elif self._prev is not None and t <= self._prev[0]:
            return self._prev[1][k], self._prev[2][k]
        return self.x[k], self.v[k]

    def _advance(self, dt: float) -> None:
        c = self.command.get()
        v = [0.0] * self.dof
        if c is not None:
            kind, vec, age = c
            if kind == "velocity":
                if age <= COMMAND_TIMEOUT_S:
                    v = list(vec)
            else:
                target = [min(self.p_max, max(-self.p_max, p)) for p in vec]
                v = [(p - x) / dt for p, x in zip(target, self.x, strict=True)]
        speed = math.sqrt(sum(a * a for a in v))
        if speed > self.v_max:
            v = [a * self.v_max / speed for a in v]
        for k in range(self.dof):
            x = self.x[k] + v[k] * dt
            if abs(x) > self.p_max:
                x, v[k] = math.copysign(self.p_max, x), 0.0
            self.x[k] = x
        self.v = v


def open_live(role: str, address: tuple[str, int], scenario: Any, node: Any) -> LiveSink:
    """The live sink of a station node: its scene, live input for a ``live`` operator,
    attached to the node's recorder.

    Raises:
        ConfigError: ``master.operator.source = "live"`` on an operator without axes.
    """
    env = scenario.slave.environment
    wall = (env.axis, env.position) if env.kind == "wall" else None
    frames = origin = None
    core = getattr(node.station, "core", None)
    plant = getattr(core, "plant", None)
    if plant is not None and hasattr(plant, "data"):
        model, data = plant.model, plant.data
        names = [model.body(i).name or f"body{i}" for i in range(1, model.nbody)]

        def frames() -> tuple[Sequence[str], Any, Any]:
            return names, data.xpos[1:].copy(), data.xquat[1:].copy()

        origin = [float(v) for v in getattr(core, "p0", (0.0, 0.0, 0.0))]
    command = None
    if role == "master" and scenario.master.operator.source == "live":
        command = LiveCommand(scenario.scenario.dof)
        safe = getattr(node, "safety", None)  # the scenario's envelope (teleop.common.scenario.safety)
        if safe is not None:
            p_max, v_max = safe.workspace, safe.velocity
        else:  # pragma: no cover - a node without an envelope
            p_max, v_max = scenario.limits.position, scenario.limits.velocity
        node.station.reference = LiveReference(command, scenario.scenario.dof, p_max, v_max)
    sink = LiveSink(role, address, wall=wall, frames=frames, slab_origin=origin, command=command)
    node.recorder.add_sink(sink)
    return sink
