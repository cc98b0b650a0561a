"""Transport benchmark: what Zenoh adds beyond the injected delay, and loop rates.

Prints, on this machine, side by side in one run:

1. one-way latency the transport adds (p50, p99, max), 1 kHz both ways on loopback:
   two processes, each publishing encoded master/slave state messages at 1 kHz with
   the real :class:`ZenohTransport` (express, DROP, REAL_TIME) while a receive thread
   polls the ring handler and stamps each arrival; latency = arrival wall clock
   minus the sender's wall clock in the message (same host, same clock). Beside it,
   in alternating rounds of the same run, its floor: bare zenoh-python (a session of
   the same configuration, one publisher with the same QoS, raw payloads of the same
   size carrying only the send stamp, the same receive thread), and the ratio
   (issue-15 target: <= 1.3x at p50 and p99);
2. delivery error: scheduled minus actual delivery of packets in a real-time run of
   both stations at 1 kHz with a constant 50 ms delay (the ``lateness`` of each
   delivered packet in the logs), and the share delivered within 1 ms;
3. real-time deadline misses of that run (step ended after its period);
4. lockstep steps per second (master steps per wall second) over Zenoh between two
   processes, and in-process.

Targets (issue 2): added latency p50 <= 200 us, p99 <= 1 ms; 99.9 % delivered within
1 ms of schedule; lockstep >= 2000 steps/s; real-time deadline misses <= 0.1 %.
Targets (issue 15), printed at the end with met / NOT met: the ideal stations at 1 kHz
both ways with deadline misses <= 0.05 %; station-path latency <= 1.3x the bare Zenoh
floor; no step starting more than 5 periods late (no loop stall) in the real-time
run. The step CPU time (thread time) of the real-time run is printed beside its wall
time: on a shared machine the wall figures measure the load as much as the code.

With ``--tls`` (issue 10) it prints instead, in one run:

5. the one-way latency of 1 above over plaintext TCP and over the authenticated
   profile (mutual TLS plus access control, certificates of ``teleop certs``), side by
   side (``--rounds`` alternating rounds sharing ``--seconds``), and what TLS adds at p50 (target: p99 below 1 ms, TLS adding at most 30 % at
   p50);
6. resident memory (VmRSS) of both station processes over a real-time run of
   ``--minutes`` (default 10) of the default scenario over the authenticated profile,
   sampled every 5 s: growth from the end of the first minute (warm-up: imports, JIT
   caches, the first log chunks) to the end, the fitted slope, and the growth over the
   second half of the run (target: growth below 2 MiB over 10 minutes). On a loaded
   machine RSS rises in steps after long stalls (a burst of packets raises the
   allocators' high-water mark) and stays flat between them.

``--log-writers process,thread`` runs the real-time phase once per value of the stations'
``log.writer`` (default ``auto``: the writer process); ``--rt-priority N`` runs it with
``TELEOP_RT_PRIORITY=N`` (without it: the scenario's ``rt_priority``, 10 by default;
0: normal scheduling).

Usage: ``.venv/bin/python benchmarks/bench_transport.py [--seconds 10] [--rounds 4] [--rt-priority N]
[--log-writers auto] [--tls [--minutes 10]]``
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np
from teleop.channel.transport import ZenohTransport
from teleop.common.runtime.mcaplog import read_topic_arrays
from teleop.common.runtime.scenario import load_scenario
from teleop.common.wire.messages import MessageCodec
from teleop.common.wire.ports import MASTER_STATE, SLAVE_STATE, keys
from teleop.demo import free_port, loopback_overrides, run_pair
from teleop.runner import run_inprocess

LIMITS = {"position": 10.0, "velocity": 50.0, "force": 1e5}


def tls_overrides(ca: str, port: int) -> list[str]:
    """The authenticated profile on loopback (after :func:`loopback_overrides`)."""
    ep = f'["tls/127.0.0.1:{port}"]'
    return [f"transport.master_listen={ep}", f"transport.slave_connect={ep}", f'transport.tls={{ca="{ca}"}}']


def latency_peer(role: str, port: int, prefix: str, seconds: float, out: str, ca: str = "") -> None:
    """One side of the latency test (run in its own process); ``ca``: over mTLS."""
    sc = load_scenario(None, loopback_overrides(port, prefix) + (tls_overrides(ca, port) if ca else []))
    send_type, recv_type = (MASTER_STATE, SLAVE_STATE) if role == "master" else (SLAVE_STATE, MASTER_STATE)
    codec = MessageCodec(dof=1, send_type=send_type, recv_type=recv_type, limits=LIMITS)
    fields = {"x_m": [0.1], "v_m": [0.0], "F_h": [1.0], "F_ed": [0.0]} if role == "master" else \
             {"x_s": [0.1], "v_s": [0.0], "F_e": [1.0]}
    lat: list[float] = []
    with ZenohTransport(sc.transport, role, keys(prefix), lockstep=False) as tr:
        tr.handshake("bench", 30.0)
        stop = threading.Event()

        def receive() -> None:
            sub = tr._sub  # blocking receive on the FIFO handler, off the GIL while waiting
            while not stop.is_set():
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(20e-6)
                    continue
                now = time.time_ns()
                msg = codec.decode(sample.payload.to_bytes())
                lat.append((now - msg.wall_ns) * 1e-9)

        th = threading.Thread(target=receive, daemon=True)
        th.start()
        period = 1_000_000
        start = time.perf_counter_ns()
        n = int(seconds * 1000)
        for k in range(n):
            target = start + k * period
            while (rem := target - time.perf_counter_ns()) > 150_000:
                time.sleep((rem - 150_000) * 1e-9)
            while time.perf_counter_ns() < target:
                time.sleep(0)
            tr.send(codec.encode(seq=k, step=k, t=k * 1e-3, wall_ns=time.time_ns(), data=fields))
        time.sleep(0.2)
        stop.set()
        th.join()
        tr.bye()
    Path(out).write_text(json.dumps(lat))


def bare_peer(role: str, port: int, prefix: str, seconds: float, out: str, size: int) -> None:
    """One side of the bare-Zenoh floor: the station's session configuration and QoS, raw
    payloads of ``size`` bytes (a flag and the send stamp), no codec, no transport class."""
    import zenoh
    from teleop.channel.transport import zenoh_config

    sc = load_scenario(None, loopback_overrides(port, prefix))
    conf = zenoh_config(sc.transport, role, sc.base_dir)
    peer = "slave" if role == "master" else "master"
    lat: list[float] = []
    heard = threading.Event()
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(f"{prefix}/bare/{role}", congestion_control=zenoh.CongestionControl.DROP,
                                        priority=zenoh.Priority.REAL_TIME, express=True)
        sub = session.declare_subscriber(f"{prefix}/bare/{peer}", zenoh.handlers.RingChannel(2048))
        stop = threading.Event()

        def receive() -> None:
            while not stop.is_set():
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(20e-6)
                    continue
                now = time.time_ns()
                raw = sample.payload.to_bytes()
                heard.set()
                if raw[0] == 1:
                    lat.append((now - struct.unpack_from("<q", raw, 1)[0]) * 1e-9)

        th = threading.Thread(target=receive, daemon=True)
        th.start()
        pad = bytes(max(0, size - 9))
        deadline = time.monotonic() + 30.0
        while not heard.is_set() and time.monotonic() < deadline:  # both subscribed
            pub.put(b"\x00" + bytes(8) + pad)
            time.sleep(0.01)
        for _ in range(5):
            pub.put(b"\x00" + bytes(8) + pad)
            time.sleep(0.01)
        period = 1_000_000
        start = time.perf_counter_ns()
        for k in range(int(seconds * 1000)):
            target = start + k * period
            while (rem := target - time.perf_counter_ns()) > 150_000:
                time.sleep((rem - 150_000) * 1e-9)
            while time.perf_counter_ns() < target:
                time.sleep(0)
            pub.put(b"\x01" + struct.pack("<q", time.time_ns()) + pad)
        time.sleep(0.2)
        stop.set()
        th.join()
    Path(out).write_text(json.dumps(lat))


def _message_size() -> int:
    codec = MessageCodec(dof=1, send_type=MASTER_STATE, recv_type=SLAVE_STATE, limits=LIMITS)
    return len(codec.encode(seq=1000, step=1000, t=1.0, wall_ns=time.time_ns(),
                            data={"x_m": [0.1], "v_m": [0.0], "F_h": [1.0], "F_ed": [0.0]}))


def bare_pair(seconds: float, tmp: Path) -> dict[str, np.ndarray]:
    """Runs both bare-Zenoh peers; latencies by receiver."""
    port, prefix = free_port(), f"teleop/bench-bare-{uuid.uuid4().hex[:6]}"
    size = _message_size()
    procs = [subprocess.Popen([sys.executable, __file__, "--seconds", str(seconds), "--bare-peer", role,
                               str(port), prefix, str(tmp / f"lat-bare-{role}.json"), str(size)])
             for role in ("slave", "master")]
    for p in procs:
        p.wait(timeout=seconds + 60)
        assert p.returncode == 0, "bare zenoh peer failed"
    return {role: np.array(json.loads((tmp / f"lat-bare-{role}.json").read_text()))
            for role in ("master", "slave")}


def _verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def pct(x: np.ndarray) -> str:
    return f"p50 {np.percentile(x, 50) * 1e6:8.1f} us   p99 {np.percentile(x, 99) * 1e6:8.1f} us   max {x.max() * 1e6:8.1f} us"


def latency_pair(seconds: float, tmp: Path, ca: str) -> dict[str, np.ndarray]:
    """Runs both latency peers (plaintext, or mTLS with ``ca``); latencies by receiver."""
    port, prefix = free_port(), f"teleop/bench-{uuid.uuid4().hex[:6]}"
    tag = "tls" if ca else "tcp"
    procs = [subprocess.Popen([sys.executable, __file__, "--seconds", str(seconds), "--peer", role,
                               str(port), prefix, str(tmp / f"lat-{tag}-{role}.json"), ca])
             for role in ("slave", "master")]
    for p in procs:
        p.wait(timeout=seconds + 60)
        assert p.returncode == 0, f"latency peer failed ({tag})"
    return {role: np.array(json.loads((tmp / f"lat-{tag}-{role}.json").read_text()))
            for role in ("master", "slave")}


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for {pid}")


def memory_run(minutes: float, tmp: Path, ca: str) -> dict[str, np.ndarray]:
    """Both stations in real time for ``minutes`` over mTLS; (t [s], RSS [MiB]) per role."""
    import os

    port = free_port()
    ov = [f"scenario.duration={minutes * 60.0}", 'scenario.clock="realtime"',
          *loopback_overrides(port, f"teleop/bench-mem-{uuid.uuid4().hex[:6]}"), *tls_overrides(ca, port)]
    cmd = [sys.executable, "-m", "teleop"]
    args = [a for o in ov for a in ("--set", o)] + ["--out", str(tmp / "mem"), "--quiet"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = {r: subprocess.Popen([*cmd, r, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=env) for r in ("slave", "master")}
    samples: dict[str, list[tuple[float, float]]] = {r: [] for r in procs}
    t0 = time.monotonic()
    while all(p.poll() is None for p in procs.values()):
        for r, p in procs.items():
            try:
                samples[r].append((time.monotonic() - t0, _rss_mib(p.pid)))
            except (OSError, RuntimeError):  # ending
                pass
        time.sleep(5.0)
    for r, p in procs.items():
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, f"{r}: {err}"
    return {r: np.array(v) for r, v in samples.items()}


def bench_tls(args: argparse.Namespace, tmp: Path) -> None:
    from teleop.certs import make_certs

    ca = str(make_certs(tmp / "certs")["ca"])
    # 5. added one-way latency, plaintext and mTLS + access control alternating in
    # rounds (a load change on a shared machine then biases neither)
    plain: dict[str, list[np.ndarray]] = {"master": [], "slave": []}
    tls: dict[str, list[np.ndarray]] = {"master": [], "slave": []}
    for _ in range(args.rounds):
        for acc, c in ((plain, ""), (tls, ca)):
            for role, lat in latency_pair(args.seconds / args.rounds, tmp, c).items():
                acc[role].append(lat)
    plain = {r: np.concatenate(v) for r, v in plain.items()}
    tls = {r: np.concatenate(v) for r, v in tls.items()}
    for role in ("master", "slave"):
        a, b = plain[role], tls[role]
        add = (np.percentile(b, 50) / np.percentile(a, 50) - 1.0) * 100
        print(f"latency to {role:6s} plaintext ({len(a)}): {pct(a)}")
        print(f"latency to {role:6s} mTLS+ACL  ({len(b)}): {pct(b)}   TLS adds {add:+.1f} % at p50")
    # 6. resident memory of both stations over a long real-time run, authenticated
    print(f"# memory: both stations, real time, {args.minutes:g} min over mTLS (sampled every 5 s)")
    mem = memory_run(args.minutes, tmp, ca)
    for role, m in mem.items():
        t, rss = m[:, 0], m[:, 1]
        warm = t >= min(60.0, t[-1] / 2)
        slope = np.polyfit(t[warm], rss[warm], 1)[0] * 60.0 if warm.sum() > 2 else float("nan")
        print(f"RSS {role:6s}: start {rss[0]:.1f} MiB, after warm-up {rss[warm][0]:.1f} MiB, end {rss[-1]:.1f} "
              f"MiB, max {rss.max():.1f} MiB; growth after warm-up {rss[-1] - rss[warm][0]:+.2f} MiB over "
              f"{(t[-1] - t[warm][0]) / 60:.1f} min (slope {slope:+.3f} MiB/min -> "
              f"{slope * 10:+.2f} MiB per 10 min); second half {rss[-1] - rss[t >= t[-1] / 2][0]:+.2f} MiB")
    (tmp / "memory.json").write_text(json.dumps({r: m.tolist() for r, m in mem.items()}))


def realtime_phase(args: argparse.Namespace, tmp: Path, writer: str, targets: list[str]) -> None:
    """Both ideal stations at 1 kHz in real time (``log.writer`` = ``writer``): delivery
    lateness, deadline misses, step times, the latest step start."""
    ov = [f"scenario.duration={args.seconds}", 'scenario.clock="realtime"', "slave.rate=1000", "slave.substep=5e-5",
          'channel.master_to_slave.delay={kind="constant", d=0.05}',
          'channel.slave_to_master.delay={kind="constant", d=0.05}', f'log.writer="{writer}"']
    out = Path(tempfile.mkdtemp(prefix=f"rt-{writer}-", dir=tmp))
    env = {"TELEOP_RT_PRIORITY": str(args.rt_priority)} if args.rt_priority is not None else {}
    load0 = os.getloadavg()[0]
    rc_m, rc_s, text = run_pair(None, ov + loopback_overrides(free_port(), f"teleop/bench-{uuid.uuid4().hex[:6]}"),
                                out, timeout_s=args.seconds * 3 + 60, env=env)
    assert rc_m == 0 and rc_s == 0, text
    fifo = "" if args.rt_priority is None else (f", SCHED_FIFO {args.rt_priority}" if args.rt_priority else ", normal scheduling")
    print(f"real time, log writer {writer!r}{fifo} (load average {load0:.2f} before, {os.getloadavg()[0]:.2f} after):")
    for role in ("master", "slave"):
        rx = read_topic_arrays(out / f"{role}.mcap", "/channel/rx")
        late = rx["lateness"][rx["event"] == "delivered"].astype(float)
        loop = json.loads((out / f"{role}.json").read_text())["loop"]
        lp = read_topic_arrays(out / f"{role}.mcap", "/loop")
        stall = float(np.max(lp["period_error"])) * 1000.0  # periods at 1 kHz
        print(f"  delivery lateness at {role:6s} ({len(late)} packets): {pct(late)}   within 1 ms: "
              f"{np.mean(late <= 1e-3) * 100:.3f} %")
        print(f"  real-time {role:6s}: {loop['steps']} steps, deadline misses {loop['deadline_misses']} "
              f"({loop['deadline_miss_ratio'] * 100:.3f} %), step time p50 {loop['step_time_p50_s'] * 1e6:.0f} us "
              f"p99 {loop['step_time_p99_s'] * 1e6:.0f} us, step CPU p50 {loop['step_cpu_p50_s'] * 1e6:.0f} us "
              f"p99 {loop['step_cpu_p99_s'] * 1e6:.0f} us, latest step start {stall:.1f} periods late, "
              f"{loop.get('scheduling', '?')}")
        targets.append(f"ideal {role:6s} 1 kHz real time, log writer {writer!r}{fifo}: deadline misses "
                       f"{loop['deadline_miss_ratio'] * 100:.3f} % vs <= 0.05 %: "
                       f"{_verdict(loop['deadline_miss_ratio'] <= 5e-4)}; latest step start "
                       f"{stall:.1f} periods late vs <= 5: {_verdict(stall <= 5.0)}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--tls", action="store_true", help="mTLS vs plaintext latency, and memory over a long run")
    ap.add_argument("--minutes", type=float, default=10.0, help="with --tls: length of the memory run [min]")
    ap.add_argument("--rounds", type=int, default=4,
                    help="alternating rounds of the latency comparison (station vs bare Zenoh; with --tls: "
                         "plaintext vs TLS)")
    ap.add_argument("--rt-priority", type=int, default=None, metavar="N",
                    help="real-time phase: the stations with TELEOP_RT_PRIORITY=N (SCHED_FIFO where allowed)")
    ap.add_argument("--log-writers", default="auto",
                    help="real-time phase: the stations' log.writer values, run side by side (e.g. process,thread)")
    ap.add_argument("--peer", nargs=5, help=argparse.SUPPRESS)
    ap.add_argument("--bare-peer", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.bare_peer:
        role, port, prefix, out, size = args.bare_peer
        bare_peer(role, int(port), prefix, args.seconds, out, int(size))
        return
    if args.peer:
        role, port, prefix, out, ca = args.peer
        latency_peer(role, int(port), prefix, args.seconds, out, ca)
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench-transport-"))
    print(f"# bench_transport: {args.seconds:g} s per phase, results in {tmp}")
    if args.tls:
        bench_tls(args, tmp)
        return

    targets: list[str] = []
    print(f"# {os.cpu_count()} CPUs, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    # 1. added one-way latency, 1 kHz both ways: the station's transport and codec, and
    # the bare Zenoh floor, in alternating rounds (a load change then biases neither)
    station: dict[str, list[np.ndarray]] = {"master": [], "slave": []}
    bare: dict[str, list[np.ndarray]] = {"master": [], "slave": []}
    for _ in range(args.rounds):
        for role, lat in latency_pair(args.seconds / args.rounds, tmp, "").items():
            station[role].append(lat)
        for role, lat in bare_pair(args.seconds / args.rounds, tmp).items():
            bare[role].append(lat)
    for role in ("master", "slave"):
        a, b = np.concatenate(station[role]), np.concatenate(bare[role])
        r50, r99 = np.percentile(a, 50) / np.percentile(b, 50), np.percentile(a, 99) / np.percentile(b, 99)
        print(f"added latency, to {role:6s} ({len(a)} packets): {pct(a)}")
        print(f"  floor: bare zenoh   ({len(b)} packets): {pct(b)}   ratio x{r50:.2f} p50, x{r99:.2f} p99")
        targets.append(f"latency to {role:6s} vs bare Zenoh: x{r50:.2f} p50, x{r99:.2f} p99 vs <= 1.3x: "
                       f"{_verdict(r50 <= 1.3 and r99 <= 1.3)}")

    # 2.-3. real-time run at 1 kHz both ways, constant 50 ms delay, once per log writer
    for writer in [w for w in args.log_writers.split(",") if w]:
        realtime_phase(args, tmp, writer, targets)

    # 4. lockstep throughput
    ov = [f"scenario.duration={args.seconds}", 'scenario.clock="lockstep"']
    rc_m, rc_s, text = run_pair(None, ov + loopback_overrides(free_port(), f"teleop/bench-{uuid.uuid4().hex[:6]}"),
                                tmp / "ls", timeout_s=args.seconds * 10 + 60)
    assert rc_m == 0 and rc_s == 0, text
    loop = json.loads((tmp / "ls" / "master.json").read_text())["loop"]
    print(f"lockstep over Zenoh: {loop['steps']} master steps in {loop['wall_s']:.2f} s = "
          f"{loop['steps_per_s']:.0f} steps/s (slave steps alongside at 250 Hz)")
    r = run_inprocess(load_scenario(None, ov), memory=False)
    print(f"lockstep in-process: {r.master.k} master steps in {r.wall_s:.2f} s = {r.master.k / r.wall_s:.0f} steps/s")
    print(f"\ntargets (issue 15; load average now {os.getloadavg()[0]:.2f}):")
    for line in targets:
        print("  " + line)


if __name__ == "__main__":
    main()
