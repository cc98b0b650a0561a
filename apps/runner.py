"""In-process lockstep run of both stations (no network): the fast transport.

Both nodes live in one process and exchange encoded packets through a
:class:`~teleop.channel.transport.LoopbackPair`; they step in simulated-time order
(the one behind goes first, the master on ties), with the same
:class:`~teleop.common.runtime.drivers.LockstepInbox` admissions as the Zenoh lockstep loop,
so a scenario gives identical results over both transports.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import teleop.master  # noqa: F401  (registers the master station factory)
import teleop.slave  # noqa: F401  (registers the slave station factory)
from teleop.channel.clock_sync import simulated_time_base
from teleop.channel.run_identity import new_run_id
from teleop.channel.transport import LoopbackPair
from teleop.common.runtime.drivers import LockstepInbox, n_steps
from teleop.common.runtime.mcaplog import McapLog
from teleop.common.runtime.node import StationNode
from teleop.common.runtime.versions import log_metadata
from teleop.common.scenario.config import Scenario

__all__ = ["InprocRun", "run_inprocess"]


@dataclass
class InprocRun:
    """Result of an in-process run: both nodes (records in memory) and timing."""

    master: StationNode
    slave: StationNode
    wall_s: float

    def steps(self) -> dict[str, int]:
        return {"master": self.master.k, "slave": self.slave.k}


def run_inprocess(scenario: Scenario, *, log_dir: str | Path | None = None,
                  memory: bool = True) -> InprocRun:
    """Runs a scenario in lockstep in this process.

    Args:
        scenario: validated scenario (its clock is ignored: this is lockstep).
        log_dir: write ``master.mcap`` and ``slave.mcap`` there, or None.
        memory: keep records in memory for metrics.
    """
    pair = LoopbackPair()
    logs: dict[str, Any] = {"master": None, "slave": None}
    if log_dir is not None:
        Path(log_dir).mkdir(parents=True, exist_ok=True)
        for role in logs:
            logs[role] = McapLog(Path(log_dir) / f"{role}.mcap", chunk_size=scenario.log.chunk_size,
                                 flush_interval_s=None,
                                 metadata={**log_metadata(scenario),
                                           "clock": simulated_time_base(role).metadata(realtime=False)})
    run_id = new_run_id()  # no handshake here: a fresh id all the same (never in a logged message)
    try:
        master = StationNode("master", scenario, send=pair.master.send, schedule="stamp",
                             log=logs["master"], memory=memory, run_id=run_id)
        slave = StationNode("slave", scenario, send=pair.slave.send, schedule="stamp",
                            log=logs["slave"], memory=memory, run_id=run_id)
        t0 = time.perf_counter()
        inbox = {"master": LockstepInbox(master), "slave": LockstepInbox(slave)}
        ends = {"master": n_steps(master), "slave": n_steps(slave)}
        # each step's records written after it, as the station loops do (the same log)
        master.recorder.defer()
        slave.recorder.defer()
        master.publish()
        slave.publish()
        ep = {"master": pair.master, "slave": pair.slave}
        while master.k < ends["master"] or slave.k < ends["slave"]:
            tm = master.k * master.period_ns if master.k < ends["master"] else None
            ts = slave.k * slave.period_ns if slave.k < ends["slave"] else None
            node = master if ts is None or (tm is not None and tm <= ts) else slave
            t_ns = node.k * node.period_ns
            box = inbox[node.role]
            box.feed(ep[node.role].drain(), t_ns)
            box.admit_until(t_ns)
            node.step()
            node.recorder.commit()
        wall = time.perf_counter() - t0
        master.recorder.defer(False)
        slave.recorder.defer(False)
    finally:
        for lg in logs.values():
            if lg is not None:
                lg.close()
    return InprocRun(master, slave, wall)
