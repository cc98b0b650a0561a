"""Chapter 5, ``render`` mode: the PnP estimate's image error against the MuJoCo scene.

Runs ``sec5_5_moving_occluder.toml`` (or ``--scenario``) in lockstep in the render mode
and, at every 20 Hz frame that measured the occluder, compares the estimated corners'
projections with the true corners' (the scene's occluder pose), for the corners in front
of the camera whose true projection lies in the image. Prints, per phase (occluder at
rest, moving, at rest again), the frame's largest corner error |ε_k| [px] and the
per-corner error rate |ε_{k+1} − ε_k| / T [px/s] (T the time between the two frames):
the figures behind the robust rows' ``detector_error`` ε (``DualArmSlave._robust_bounds``:
ρ_v = rate_noise + ε / T). Extra ``--set``-style overrides follow the options.

    .venv/bin/python benchmarks/pnp_error.py [--scenario FILE] [KEY=VALUE ...]
"""

from __future__ import annotations

import argparse

from teleop.common.stations.arm_view import prepare_offscreen_gl

prepare_offscreen_gl(True)  # before MuJoCo loads

import numpy as np  # noqa: E402

from teleop.common.runtime.scenario import load_scenario  # noqa: E402
from teleop.runner import run_inprocess  # noqa: E402
from teleop.slave.dual_arm import DualArmSlave  # noqa: E402


def _pct(x: np.ndarray) -> str:
    x = x[np.isfinite(x)]
    if not len(x):
        return "none"
    return "n=%d p50 %.1f p90 %.1f p99 %.1f max %.1f" % (len(x), *np.percentile(x, [50, 90, 99, 100]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="deploy/scenarios/sec5_5_moving_occluder.toml")
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args()
    frames: list[tuple[float, np.ndarray]] = []
    measured = DualArmSlave.camera_frame

    def camera_frame(self: DualArmSlave, t: float) -> tuple[bool, bool]:
        seen = measured(self, t)
        sc = self.scene
        k = sc.kinematics(sc.q)
        R, o = k["R_c"], k["o_c"]
        Pe = (self._boxes[1] - o) @ R
        Pt = (self.occluder.vertices(sc.occluder_center) - o) @ R
        ok = (Pe[:, 2] > 0.05) & (Pt[:, 2] > 0.05)
        pe = self.cam.project(np.where(ok[:, None], Pe, 1.0))
        pt = self.cam.project(np.where(ok[:, None], Pt, 1.0))
        use = ok & np.all((pt >= 0) & (pt <= np.array([self.cam.width, self.cam.height])), axis=1) & seen[1]
        frames.append((t, np.where(use[:, None], pe - pt, np.nan)))
        return seen

    DualArmSlave.camera_frame = camera_frame  # type: ignore[method-assign]
    sc = load_scenario(a.scenario, ["scenario.clock=lockstep", 'slave.options.camera.mode="render"', *a.overrides])
    run_inprocess(sc)
    t = np.array([f[0] for f in frames])
    E = np.array([f[1] for f in frames])                       # (K, 8, 2), nan: not usable
    en = np.linalg.norm(E, axis=2)
    worst = np.array([np.nanmax(r) if np.isfinite(r).any() else np.nan for r in en])
    rate = np.linalg.norm(E[1:] - E[:-1], axis=2) / np.diff(t)[:, None]
    path = getattr(sc.slave.options.get("occluder", {}), "get", lambda *_: None)("path")
    cuts = [0.0, float(path[1][0]), float(path[-1][0]), float(t[-1]) + 1.0] if path and len(path) >= 3 else [0.0, float(t[-1]) + 1.0]
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        m = (t >= lo) & (t < hi)
        print(f"t in [{lo:.1f}, {hi:.1f}) s: |eps_k| [px] {_pct(worst[m])}; |eps_k+1 - eps_k|/T [px/s] {_pct(rate[m[1:]].ravel())}")
    print(f"all frames: |eps_k| [px] {_pct(worst)}; |eps_k+1 - eps_k|/T [px/s] {_pct(rate.ravel())}")


if __name__ == "__main__":
    main()
