"""Message codec and validation (msgpack, schema of :mod:`teleop.common.wire.ports`).

A received message is decoded and validated before anything uses it: schema version,
message type, exact field set (envelope, payload and the scheme's extra fields),
run id, vector lengths, finite values and magnitude bounds (the position, velocity
and force limits the node derives from ``[limits]``). A message that fails raises
:class:`~teleop.common.errors.MessageError` with a short ``reason`` (``"decode"``,
``"version"``, ``"type"``, ``"fields"``, ``"run"``, ``"envelope"``, ``"shape"``,
``"non_finite"``, ``"bound"``); the caller counts and logs it and never applies it.
Nothing else can escape :meth:`MessageCodec.decode`, whatever the bytes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from teleop.common.errors import MessageError
from teleop.common.wire.ports import ENVELOPE, MESSAGE_FIELDS, SCHEMA_VERSION, Field

_F64 = np.dtype(np.float64)

__all__ = ["Message", "MessageCodec"]


@dataclass(frozen=True, slots=True)
class Message:
    """A validated state message.

    Attributes:
        type: message type (``"master_state"`` ...).
        seq: sender's sequence number.
        step: sender's control step.
        t: stamp: sender's time of the state [s].
        wall_ns: send instant [ns] on the run's common clock (real time), or 0.
        data: payload fields; vectors as float arrays of shape (dof,), scalars as float.
    """

    type: str
    seq: int
    step: int
    t: float
    wall_ns: int
    data: Mapping[str, Any]


class MessageCodec:
    """Encodes outgoing and validates incoming messages of one station.

    Args:
        dof: vector length.
        send_type: type of the messages this station sends.
        recv_type: type of the messages it accepts.
        send_extra: scheme fields added to outgoing messages (scalars, energy bound).
        recv_extra: scheme fields required in incoming messages.
        limits: ``{"position": m, "velocity": m/s, "force": N}`` magnitude bounds.
        run_id: the run id sent and required (u64; set :attr:`run_id` after the handshake).
    """

    def __init__(self, *, dof: int, send_type: str, recv_type: str,
                 send_extra: Sequence[str] = (), recv_extra: Sequence[str] = (),
                 limits: Mapping[str, float], run_id: int = 0) -> None:
        self.dof = dof
        self.run_id = run_id
        self.send_type = send_type
        self.recv_type = recv_type
        self._send_fields = MESSAGE_FIELDS[send_type] + tuple(
            Field(n, "scalar", "energy") for n in send_extra)
        self._recv_fields = MESSAGE_FIELDS[recv_type] + tuple(
            Field(n, "scalar", "energy") for n in recv_extra)
        self._send_kinds = tuple((f.name, f.kind == "vector") for f in self._send_fields)
        self._recv_names = frozenset(ENVELOPE) | {f.name for f in self._recv_fields}
        self._limits = {**limits, "energy": math.inf}
        self._packer = msgpack.Packer(use_bin_type=True)

    def __repr__(self) -> str:
        return (f"MessageCodec(dof={self.dof}, send={self.send_type}"
                f"+{[f.name for f in self._send_fields]}, recv={self.recv_type})")

    @property
    def send_fields(self) -> tuple[Field, ...]:
        return self._send_fields

    @property
    def recv_fields(self) -> tuple[Field, ...]:
        return self._recv_fields

    def encode(self, *, seq: int, step: int, t: float, wall_ns: int,
               data: Mapping[str, Any]) -> bytes:
        """Packs one outgoing message; ``data`` holds exactly the send fields."""
        msg: dict[str, Any] = {"v": SCHEMA_VERSION, "type": self.send_type, "run": self.run_id, "seq": seq,
                               "step": step, "t": t, "wall": wall_ns}
        for name, vector in self._send_kinds:
            value = data[name]
            if not vector:
                msg[name] = float(value)
            elif type(value) is np.ndarray and value.dtype == _F64 and value.ndim == 1:
                msg[name] = value.tolist()  # the same Python floats as float(x) per entry
            else:
                msg[name] = [float(x) for x in value]
        return self._packer.pack(msg)

    def decode(self, raw: bytes) -> Message:
        """Decodes and validates one incoming message.

        Raises:
            MessageError: the message is malformed; its ``reason`` says how.
        """
        if len(raw) > _MAX_PACKET:
            raise MessageError("decode", f"{len(raw)} bytes > {_MAX_PACKET}")
        try:
            msg = msgpack.unpackb(raw, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types
            raise MessageError("decode", f"not a msgpack message: {str(exc)[:80]}") from None
        if not isinstance(msg, dict):
            raise MessageError("decode", f"not a map but {type(msg).__name__}")
        v = msg.get("v")
        if type(v) is not int or v != SCHEMA_VERSION:
            raise MessageError("version", f"schema version {_short(v)}, expected {SCHEMA_VERSION}")
        if msg.get("type") != self.recv_type:
            raise MessageError("type", f"type {_short(msg.get('type'))}, expected {self.recv_type!r}")
        names = msg.keys()
        if names != self._recv_names:
            missing = sorted(self._recv_names - names)
            extra = sorted(_short(n) for n in set(names) - self._recv_names)[:5]
            raise MessageError("fields", f"missing {missing}, unexpected {extra}")
        run = msg["run"]
        if type(run) is not int or run != self.run_id:
            raise MessageError("run", f"run id {_short(run)} is not this run's")
        seq, step, t, wall = msg["seq"], msg["step"], msg["t"], msg["wall"]
        if not (_is_int(seq) and seq >= 0 and _is_int(step) and step >= 0 and _is_int(wall)):
            raise MessageError("envelope", f"seq/step/wall must be integers >= 0: "
                                           f"{_short(seq)} {_short(step)} {_short(wall)}")
        if not (type(t) is float and -_MAX_STAMP <= t <= _MAX_STAMP):  # NaN fails too
            raise MessageError("envelope", f"stamp t must be a float within ±{_MAX_STAMP:g} s: {_short(t)}")
        data: dict[str, Any] = {}
        dof = self.dof
        for f in self._recv_fields:
            value = msg[f.name]
            limit = self._limits[f.bound]
            if f.kind == "vector":
                if type(value) is not list or len(value) != dof:
                    raise MessageError("shape", f"{f.name} must be {dof} numbers, got {_short(value)}")
                for x in value:
                    tx = type(x)
                    if tx is not float and tx is not int:
                        raise MessageError("shape", f"{f.name} has a non-number: {_short(value)}")
                    if not -limit <= x <= limit:  # NaN fails the comparison too
                        _bad_value(f, x, limit)
                data[f.name] = np.array(value, dtype=float)
            else:
                tx = type(value)
                if tx is not float and tx is not int:
                    raise MessageError("shape", f"{f.name} must be a number, got {_short(value)}")
                if not -limit <= value <= limit:
                    _bad_value(f, value, limit)
                data[f.name] = float(value)
        return Message(self.recv_type, seq, step, t, wall, data)



def _bad_value(f: Field, x: float, limit: float) -> None:
    """Raises the error of a value outside its bound (or not finite)."""
    if not math.isfinite(x):
        raise MessageError("non_finite", f"{f.name} has {x!r}")
    raise MessageError("bound", f"|{f.name}| = {abs(x):g} > {limit:g} ({f.bound} limit)")


def _is_int(x: Any) -> bool:
    return type(x) is int


def _short(x: Any) -> str:
    """``repr`` cut to 40 characters (a hostile packet's values go into the log)."""
    r = repr(x)
    return r if len(r) <= 40 else r[:37] + "..."


#: Largest stamp accepted by the codec [s] (31 years: ns stamps stay well inside int64).
_MAX_STAMP = 1e9

#: Longest packet decoded [bytes] (a state message of dof 3 with scheme fields is < 300).
_MAX_PACKET = 4096


def encode_control(kind: str, role: str, **extra: Any) -> bytes:
    """Packs a control message (``hello``/``bye``) of the handshake."""
    return msgpack.packb({"v": SCHEMA_VERSION, "type": kind, "role": role, **extra}, use_bin_type=True)


def decode_control(raw: bytes) -> dict[str, Any] | None:
    """Unpacks a control message; None when it is not a valid one (ignored)."""
    try:
        msg = msgpack.unpackb(raw, raw=False)
    except Exception:
        return None
    if not isinstance(msg, dict) or msg.get("v") != SCHEMA_VERSION or "type" not in msg:
        return None
    return msg
