"""A rogue station: its own Zenoh session, no credentials, publishing on both state keys.

Run as a script (``python tests/_rogue.py --port P --prefix K --per-class N``): it
connects to the master's loopback listen port, sniffs both state keys until it has
seen genuine traffic both ways (which gives it the run id and the current sequence
numbers: the transport is plaintext), then sends, on both keys, ``N`` packets of each
class, pausing between classes so that the test can see genuine traffic resume:

- ``random``: random bytes of random lengths;
- ``malformed``: msgpack of many shapes (scalars, arrays, deep nesting, maps with
  missing, extra or mistyped fields, huge integers, NaN, bytes, ext types, truncated
  and padded packets);
- ``replay_same``: genuine packets of this run, captured and sent again;
- ``replay_previous``: genuine packets of a previous run (``--previous FILE``);
- ``future``: genuine packets with far-future sequence numbers (up to 2^64 - 1);
- ``stamps``: genuine packets with huge, tiny and non-finite stamps;
- ``forged``: plausible states (the current sequence numbers, small offsets of
  position and force) and jumps to the edge of the limits.

It prints one JSON line: packets sent per class and key, and the classes' time windows.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import time
from typing import Any

import msgpack

CLASSES = ("random", "malformed", "replay_same", "replay_previous", "future", "stamps", "forged")


def _malformed(rng: random.Random, good: dict[str, Any]) -> bytes:
    """One malformed packet, of one of many shapes."""
    k = rng.randrange(24)
    if k == 0:
        return msgpack.packb(rng.choice([None, True, 0, -1, 2**64 - 1, 1.5, "x", b"y", [], {}]))
    if k == 1:
        return msgpack.packb([good] * rng.randrange(1, 4))
    if k == 2:  # deep nesting
        depth = rng.choice([100, 1000, 3000])
        return b"\x91" * depth + b"\xc0"
    if k == 3:
        return msgpack.packb({key: val for key, val in good.items() if key != rng.choice(list(good))})
    if k == 4:
        return msgpack.packb({**good, "extra": rng.random()})
    if k == 5:
        return msgpack.packb({**good, rng.choice(list(good)): rng.choice([None, "s", b"b", [1], {"a": 1}, True])})
    if k == 6:
        return msgpack.packb({**good, "seq": -rng.randrange(1, 2**63)})
    if k == 7:
        return msgpack.packb({**good, "seq": float(good["seq"])})
    if k == 8:
        field = rng.choice([f for f in good if isinstance(good[f], list)])
        return msgpack.packb({**good, field: [math.nan] * len(good[field])})
    if k == 9:
        field = rng.choice([f for f in good if isinstance(good[f], list)])
        return msgpack.packb({**good, field: [math.inf, -math.inf][: len(good[field])] or [math.inf]})
    if k == 10:
        field = rng.choice([f for f in good if isinstance(good[f], list)])
        return msgpack.packb({**good, field: [0.0] * rng.choice([0, 2, 3, 1000])})
    if k == 11:
        field = rng.choice([f for f in good if isinstance(good[f], list)])
        return msgpack.packb({**good, field: [b"\x00" * 8] * len(good[field])})
    if k == 12:
        return msgpack.packb({**good, "v": rng.choice([0, 1, 3, "2", 2.0, True])})
    if k == 13:
        return msgpack.packb({**good, "type": rng.choice(["hello", "bye", "master_state", "slave_state", 7])})
    if k == 14:
        raw = msgpack.packb(good)
        return raw[: rng.randrange(1, len(raw))]
    if k == 15:
        return msgpack.packb(good) + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 20)))
    if k == 16:
        return msgpack.packb({**good, "run": rng.choice([None, -1, 1.0, "run", good["run"] + 1])})
    if k == 17:
        return msgpack.packb(msgpack.ExtType(rng.randrange(128), b"\x00" * 16))
    if k == 18:
        return msgpack.packb({1: 2, 3: 4}, strict_types=False)
    if k == 19:  # a big string (beyond the receiver's size bound)
        return msgpack.packb({**good, "type": "x" * rng.choice([100, 5000])})
    if k == 20:
        return msgpack.packb({**good, "t": rng.choice([None, "0.1", 1, True, [0.1]])})
    if k == 21:
        field = rng.choice([f for f in good if isinstance(good[f], list)])
        return msgpack.packb({**good, field: [2**64 - 1] * len(good[field])})
    if k == 22:  # a map header claiming many entries
        return b"\xdf\xff\xff\xff\xff" + msgpack.packb("v") + msgpack.packb(2)
    return b"\xdd\xff\xff\xff\xff"  # an array header claiming 4 billion items


def _build(cls: str, key: str, n: int, rng: random.Random, seen: dict[str, list[dict[str, Any]]],
           previous: dict[str, list[bytes]], limits: dict[str, float], period: dict[str, float]) -> list[bytes]:
    """``n`` packets of class ``cls`` for state key ``key`` (``master``/``slave``)."""
    caps = seen[key]
    good = caps[-1]
    if cls == "random":
        return [rng.randbytes(rng.randrange(0, 300)) for _ in range(n)]
    if cls == "malformed":
        return [_malformed(rng, good) for _ in range(n)]
    if cls == "replay_same":
        return [msgpack.packb(caps[i % len(caps)]) for i in range(n)]
    if cls == "replay_previous":
        prev = previous[key]
        return [prev[i % len(prev)] for i in range(n)]
    T = period[key]
    if cls == "future":
        out = []
        for _ in range(n):
            seq = rng.choice([good["seq"] + rng.randrange(1000, 10**6), 2**62, 2**63, 2**64 - 1,
                              rng.randrange(2**64), good["seq"] + 10**9])
            t = rng.choice([seq * T, good["t"], 1e18])
            out.append(msgpack.packb({**good, "seq": seq, "step": seq, "t": t}))
        return out
    if cls == "stamps":
        stamps = [1e300, -1e300, 1e-300, 5e-324, -0.0, math.inf, -math.inf, math.nan, 1e9, 1.7e308,
                  good["t"] + 1e3, good["t"] - 1e3, -good["t"]]
        return [msgpack.packb({**good, "t": rng.choice(stamps)}) for _ in range(n)]
    # forged: plausible states at the current sequence numbers, and jumps to the limits
    pos, vel, force = ("x_m", "v_m", ("F_h", "F_ed")) if key == "master" else ("x_s", "v_s", ("F_e",))
    out = []
    for i in range(n):
        base = caps[-1 - (i % min(len(caps), 50))]
        msg = dict(base)
        ahead = rng.randrange(0, 4)
        msg["seq"] = msg["step"] = base["seq"] + ahead
        msg["t"] = msg["seq"] * T
        if i % 4 == 3:  # a jump to the edge of the limits
            msg[pos] = [rng.choice([-1, 1]) * 0.999 * limits["workspace"] for _ in base[pos]]
            msg[vel] = [rng.choice([-1, 1]) * 0.999 * limits["velocity"] for _ in base[vel]]
            for f in force:
                msg[f] = [rng.choice([-1, 1]) * 0.999 * limits["force"] for _ in base[f]]
        else:  # plausible: 1 mm and 3 N off the genuine state
            msg[pos] = [x + rng.uniform(-1e-3, 1e-3) for x in base[pos]]
            for f in force:
                msg[f] = [x + rng.uniform(-3.0, 3.0) for x in base[f]]
        out.append(msgpack.packb(msg))
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--prefix", required=True)
    p.add_argument("--per-class", type=int, default=10_000)
    p.add_argument("--previous", help="msgpack file {'master': [bytes], 'slave': [bytes]} of a previous run")
    p.add_argument("--limits", default="{}", help="JSON: workspace, velocity, force of the scenario")
    p.add_argument("--periods", default='{"master": 0.001, "slave": 0.004}')
    p.add_argument("--pause", type=float, default=0.3, help="quiet time after each class [s]")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rate", type=float, default=0.0, help="packets per second and key (0: as fast as it can)")
    args = p.parse_args()

    import socket

    import zenoh

    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:  # the master listens once it has started
        try:
            socket.create_connection(("127.0.0.1", args.port), timeout=0.2).close()
            break
        except OSError:
            time.sleep(0.05)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    # It listens too: Zenoh's gossip then has the slave (which only connects) connect to
    # it, as to any peer of the mesh, so it hears and reaches both stations.
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        own = probe.getsockname()[1]
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{own}"]))
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{args.port}"]))
    rng = random.Random(args.seed)
    limits = json.loads(args.limits)
    period = json.loads(args.periods)
    previous: dict[str, list[bytes]] = {"master": [], "slave": []}
    if args.previous:
        with open(args.previous, "rb") as f:
            previous = msgpack.unpackb(f.read(), raw=False)
    keys = {role: f"{args.prefix}/{role}/state" for role in ("master", "slave")}
    seen: dict[str, list[dict[str, Any]]] = {"master": [], "slave": []}
    report: dict[str, Any] = {"sent": {}, "windows": {}, "seen": {}}
    with zenoh.open(conf) as session:
        subs = {role: session.declare_subscriber(k, zenoh.handlers.FifoChannel(1 << 16)) for role, k in keys.items()}
        pubs = {role: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for role, k in keys.items()}

        def sniff() -> None:
            for role, sub in subs.items():
                while (sample := sub.try_recv()) is not None:
                    try:
                        msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
                    except Exception:
                        continue
                    if isinstance(msg, dict) and msg.get("type") == f"{role}_state" and "run" in msg:
                        caps = seen[role]
                        if not caps or caps[-1]["run"] == msg["run"]:
                            caps.append(msg)
                            del caps[:-5000]

        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not (len(seen["master"]) > 200 and len(seen["slave"]) > 50):
            sniff()
            time.sleep(0.002)
        if not (seen["master"] and seen["slave"]):
            print(json.dumps({"error": "no genuine traffic seen"}))
            return
        b0 = time.monotonic()
        built = {cls: {role: _build(cls, role, args.per_class, rng, seen, previous, limits, period)
                       for role in keys} for cls in CLASSES if cls != "forged"}
        report["build_s"] = time.monotonic() - b0
        t0 = time.monotonic()
        for cls in CLASSES:
            sniff()
            chunk = 2000  # forged states are built from the latest capture, chunk by chunk
            batch = built.get(cls) or {role: _build(cls, role, chunk, rng, seen, previous, limits, period)
                                       for role in keys}
            start = time.monotonic() - t0
            for i in range(args.per_class):
                if args.rate > 0 and i % 100 == 0:  # paced: a burst of 100, then wait for the schedule
                    due = t0 + start + i / args.rate
                    while time.monotonic() < due:
                        time.sleep(0.0005)
                j = i % chunk if cls == "forged" else i
                for role in keys:
                    pubs[role].put(batch[role][j])
                if i % chunk == chunk - 1:
                    sniff()  # keep the capture (and the forged states) current
                    if cls == "forged":
                        batch = {role: _build(cls, role, chunk, rng, seen, previous, limits, period)
                                 for role in keys}
            report["sent"][cls] = {role: args.per_class for role in keys}
            report["windows"][cls] = [start, time.monotonic() - t0]
            t_end = time.monotonic() + args.pause
            while time.monotonic() < t_end:
                sniff()
                time.sleep(0.005)
        report["seen"] = {role: len(v) for role, v in seen.items()}
    print(json.dumps(report))


if __name__ == "__main__":
    main()
