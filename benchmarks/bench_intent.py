"""Step time of the Sec. 6.3 control loop with and without the intent networks.

The loop (sensor, admittance (6.7), assistance (6.9)-(6.13), inverse kinematics, servo,
MuJoCo physics) runs at Ts = 4 ms; the networks run at 5 Hz on their own thread
(``InferenceWorker`` in its real-time mode: the loop never waits). Three runs of the
same loop, as fast as it goes:

- ``stub``: a fixed estimate (no networks at all);
- ``networks``: the shipped predictor + LSTM on the inference thread, real time (never waited for);
- ``process``: the same in their own process (``ProcessInferenceWorker``: no shared GIL);
- ``inline``: the same networks called on the control thread (what the worker avoids).

For each, the step time over all ticks and over the ticks that hand a sample to the
networks. Also the networks' own time per 5 Hz sample. The load average is printed:
compare figures only within one run.

Run:  ``.venv/bin/python benchmarks/bench_intent.py [--seconds 20]``
"""

from __future__ import annotations

import argparse
import functools
import os
import time

import numpy as np
import torch
from teleop.common.intent.assist import Admittance, Assistance, WorkspaceMap
from teleop.common.intent.data import DEFAULT_GOALS
from teleop.common.intent.models import IntentEstimator, load_models, make_estimator
from teleop.common.intent.models_stub import FixedEstimate
from teleop.common.intent.worker import InferenceWorker, ProcessInferenceWorker
from teleop.common.stations.hands_on import AssistedLoop, HandsOnArm, SimulatedHuman
from teleop.common.stations.hands_on_experiment import _segments, load_assist_scenario, make_subjects


class _Inline:
    """The networks on the control thread: poll() runs the job submitted last."""

    def __init__(self, est) -> None:
        self.est, self.latest, self._job = est, None, None

    def submit(self, tick, pos, vel, reset=False) -> None:
        if reset:
            self.est.reset()
        self.latest = self.est.step(pos, vel)

    def poll(self, tick):
        return self.latest

    def close(self) -> None:
        pass


def run(kind: str, seconds: float, nets) -> tuple[np.ndarray, np.ndarray]:
    a, e = load_assist_scenario(None)
    wmap = WorkspaceMap(np.array(a.workspace_origin), a.workspace_size)
    s = make_subjects(e)[0]
    box: list = []
    arm = HandsOnArm(a.period, lambda t, x, v: box[0].force(t, x, v), force_noise=a.force_noise)
    human = SimulatedHuman(_segments(e, wmap), arm.p0, s.stiffness, s.damping, lambda d: max(1.0, d / s.speed))
    box.append(human)
    if kind == "stub":
        worker = InferenceWorker(FixedEstimate(np.array([0.1, 0.7, 0.1, 0.1])), lockstep=False)
    elif kind == "networks":
        worker = InferenceWorker(IntentEstimator(nets["predictor"], nets["lstm"]), lockstep=False)
    elif kind == "process":
        worker = ProcessInferenceWorker(functools.partial(make_estimator, None, "lstm"))
        time.sleep(5.0)  # let the child import torch and load the models before timing
    else:
        worker = _Inline(IntentEstimator(nets["predictor"], nets["lstm"]))
    goals = np.array([wmap.to_robot(g) for g in DEFAULT_GOALS])
    loop = AssistedLoop(arm, human, Admittance(a.mass, a.damping, a.period), Assistance(goals, a.threshold, a.slope),
                        worker, wmap, rate_ticks=a.rate_ticks)
    n = int(seconds / a.period)
    dt = np.zeros(n)
    for k in range(n):
        t0 = time.perf_counter()
        loop.step()
        dt[k] = time.perf_counter() - t0
    worker.close()
    sample_ticks = np.arange(n) % a.rate_ticks == 0
    return dt, sample_ticks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    args = ap.parse_args()
    torch.set_num_threads(1)
    nets = load_models()
    est = IntentEstimator(nets["predictor"], nets["lstm"])
    ts = []
    for _ in range(200):
        t0 = time.perf_counter()
        est.step(np.random.rand(3), np.random.rand(3) * 0.1)
        ts.append(time.perf_counter() - t0)
    print(f"load average {os.getloadavg()[0]:.2f}; networks per 5 Hz sample: median {1e3 * np.median(ts):.3f} ms, "
          f"p99 {1e3 * np.percentile(ts, 99):.3f} ms")
    print(f"{'run':10s} {'all ticks: median':>18s} {'p99':>8s} {'max':>8s} | {'sample ticks: median':>21s} {'p99':>8s} {'max':>8s}  [ms]")
    for kind in ("stub", "networks", "process", "inline"):
        dt, st = run(kind, args.seconds, nets)
        a, s = dt * 1e3, dt[st] * 1e3
        print(f"{kind:10s} {np.median(a):18.3f} {np.percentile(a, 99):8.3f} {a.max():8.3f} | "
              f"{np.median(s):21.3f} {np.percentile(s, 99):8.3f} {s.max():8.3f}")
    print("budget: Ts = 4 ms per tick")


if __name__ == "__main__":
    main()
