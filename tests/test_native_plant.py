"""The opt-in compiled plant period (``MujocoPlant(kernel="native")``, ``options.plant_kernel``).

It must follow the Python physics-step loop to rounding (libm's tanh/exp against
numpy's), with the same friction torque logged, the same force read back and the same
errors; a bad value is a ConfigError naming the key.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from teleop.channel.schemes.base import SlaveReference
from teleop.common.control.mpsmc.friction import StribeckFriction
from teleop.common.control.robot_model import RobotModel
from teleop.common.errors import ConfigError
from teleop.common.runtime.scenario import load_scenario
from teleop.common.sim.plants.arm import arm_plant
from teleop.common.sim.plants.contact import SiteForce
from teleop.common.stations.arm import ForceAtTcp

ARM = str(Path(__file__).resolve().parent.parent / "deploy" / "scenarios" / "sec4_7_arm.toml")


def _scenario(pk: str, extra: list[str] = ()):
    return load_scenario(ARM, ["master.rate=1000", "slave.rate=1000", f'master.options.plant_kernel="{pk}"',
                               f'slave.options.plant_kernel="{pk}"', *extra])


def _slave_press(pk: str, ticks: int, slab_in_c: bool = True) -> np.ndarray:
    """The slave arm pressed 2 cm into its slab by a ramped reference; per tick q, q', F_e, tau_f.

    ``slab_in_c=False``: the compiled period calls ``force_on_robot`` instead of evaluating
    the slab from its numbers (``ForceAtTcp.native_law``)."""
    from teleop.common.sim.plants.mujoco_plant import _NativePeriod
    from teleop.slave.arm import ArmSlave

    s = ArmSlave(_scenario(pk, ["slave.environment.position=0.0005"]))
    w = s.wall
    assert w.enabled
    assert s.core.law.native_law == (1, w.axis, w.x_e, w.Ke, w.De)
    if not slab_in_c:
        s.core.law.native_law = None
        s.core.plant._native = _NativePeriod(s.core.plant)
    rows = []
    for k in range(ticks):
        t = k * 1e-3
        x = np.zeros(3)
        x[w.axis] = min(1.0, t / 0.25) * (w.x_e + 0.02)
        s.step(t, 1e-3, SlaveReference(x, np.zeros(3), np.zeros(3), np.zeros(3)), 0.0)
        d = s.core.plant.data
        rows.append(np.concatenate([d.qpos, d.qvel, s.F, s.core.record["tau_friction"], s.core.law.force]))
    return np.array(rows)


def test_slave_press_follows_the_python_plant_to_rounding():
    a = _slave_press("numpy", 400)
    b = _slave_press("native", 400)
    assert np.abs(a[:, 14:17]).max() > 0.1  # it did press the slab (F_e in N, ~0.4 N here)
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)


def test_slab_evaluated_in_c_gives_the_python_laws_bits():
    """The slab (3.81) as numbers in the compiled period: the same bits as the period
    calling ArmSlave.force_on_robot at every physics step (contact force logged too)."""
    a = _slave_press("native", 400, slab_in_c=False)
    b = _slave_press("native", 400, slab_in_c=True)
    assert np.abs(a[:, 14:17]).max() > 0.1
    np.testing.assert_array_equal(b, a)


def test_grip_evaluated_in_c_gives_the_python_laws_bits():
    """The operator's grip as numbers per period (references at the physics-step times):
    the same bits as the compiled period calling ArmMaster.grip at every physics step."""
    from teleop.common.sim.plants.mujoco_plant import _NativePeriod
    from teleop.master.arm import ArmMaster

    rows = {}
    for grip_in_c in (False, True):
        m = ArmMaster(_scenario("native", ["master.operator.start_delay=0.0"]))
        assert m.core.law.period_law is not None
        if not grip_in_c:
            m.core.law.native_law = None
            m.core.plant._native = _NativePeriod(m.core.plant)
        out = []
        for k in range(300):
            m.step(k * 1e-3, 1e-3, np.zeros(3))
            d = m.core.plant.data
            out.append(np.concatenate([d.qpos, d.qvel, m.F_h, m.core.law.force, m.core.record["tau_friction"]]))
        rows[grip_in_c] = np.array(out)
    assert np.abs(rows[False][:, 17:20]).max() > 0.02  # the grip pulled
    np.testing.assert_array_equal(rows[True], rows[False])


def test_a_malformed_numeric_force_law_is_refused():
    true = RobotModel.panda()
    for spec in ((2, 0, 0.0, 1e3, 1.0), (1, 3, 0.0, 1e3, 1.0), (1, 0, 0.0), (2, 1.0, 1.0, np.zeros(5)), ("x",)):
        tcp = ForceAtTcp(lambda t, x, v: np.zeros(3), np.zeros(3), native_law=spec)
        p = arm_plant(true.pin_model, 0.002, sites={"ee": "panda_hand_tcp"}, environments=[tcp], kernel="native")
        with pytest.raises((ValueError, TypeError)):
            p.step(np.zeros(7))


def test_master_grip_follows_the_python_plant_to_rounding():
    from teleop.master.arm import ArmMaster

    rows = {}
    for pk in ("numpy", "native"):
        m = ArmMaster(_scenario(pk, ["master.operator.start_delay=0.0"]))
        out = []
        # closed loop, the MPSMC amplifies a rounding difference: ~1e-18 for 100 ticks,
        # 2e-12 at 200, 4e-10 at 300 (measured)
        for k in range(200):
            m.step(k * 1e-3, 1e-3, np.zeros(3))
            d = m.core.plant.data
            out.append(np.concatenate([d.qpos, d.qvel, m.F_h, m.core.record["tau_friction"]]))
        rows[pk] = np.array(out)
    assert np.abs(rows["numpy"][:, 14:17]).max() > 0.02  # the grip pulled (F_h ~0.05 N here)
    np.testing.assert_allclose(rows["native"], rows["numpy"], rtol=0, atol=1e-9)


@pytest.mark.parametrize("friction", [None, "smooth", "sign"])
def test_plant_without_environment_and_with_each_friction(friction):
    true = RobotModel.panda()
    fr = None if friction is None else StribeckFriction(np.full(7, 0.2), np.full(7, 0.8), np.full(7, 1.0), np.full(7, 10.0),
                                                        smoothing=0.05 if friction == "smooth" else 0.0)
    plants = [arm_plant(true.pin_model, 0.002, friction=fr, timestep=0.0005, kernel=k) for k in ("numpy", "native")]
    tau = np.array([1.0, -2.0, 0.5, 1.5, -0.3, 0.2, 0.1])
    for p in plants:
        p.reset(np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]))
        for _ in range(50):
            p.step(tau)
    a, b = plants
    np.testing.assert_allclose(b.data.qpos, a.data.qpos, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.data.qvel, a.data.qvel, rtol=0, atol=1e-9)
    assert b.time == a.time
    if fr is not None:
        np.testing.assert_allclose(b.friction_torque_start, a.friction_torque_start, rtol=0, atol=1e-12)


def test_bad_kernel_values_are_config_errors():
    from teleop.slave.arm import ArmSlave

    with pytest.raises(ConfigError) as e:
        ArmSlave(_scenario("fortran"))
    assert e.value.key == "slave.options.plant_kernel"
    true = RobotModel.panda()
    with pytest.raises(ConfigError) as e:
        arm_plant(true.pin_model, 0.002, kernel="fortran")
    assert e.value.key == "kernel"
    # more than one environment, or one the compiled period cannot evaluate
    tcp = ForceAtTcp(lambda t, x, v: np.zeros(3), np.zeros(3))
    for envs in ([tcp, tcp], [SiteForce("ee", lambda t: np.zeros(3))]):
        with pytest.raises(ConfigError) as e:
            arm_plant(true.pin_model, 0.002, sites={"ee": "panda_hand_tcp"}, environments=envs, kernel="native")
        assert e.value.key == "kernel" and "native_spec" in str(e.value)


def test_a_force_law_error_propagates():
    true = RobotModel.panda()

    def law(t, x, v):
        raise RuntimeError("grip sensor unplugged")

    tcp = ForceAtTcp(law, np.zeros(3))
    p = arm_plant(true.pin_model, 0.002, sites={"ee": "panda_hand_tcp"}, environments=[tcp], kernel="native")
    with pytest.raises(RuntimeError, match="unplugged"):
        p.step(np.zeros(7))


def test_mujoco_warnings_and_bad_torques_raise_as_in_python():
    from teleop.common.sim.plants import PlantError

    true = RobotModel.panda()
    for kernel in ("numpy", "native"):
        p = arm_plant(true.pin_model, 0.002, timestep=0.0005, kernel=kernel)
        p.reset(np.zeros(7))
        with pytest.raises(PlantError) as exc:
            p.step(np.full(7, 1e30))
        assert "mjWARN_BADQACC" in exc.value.warnings, kernel
        with pytest.raises(PlantError, match="non-finite"):
            p.step(np.array([np.nan, 0, 0, 0, 0, 0, 0]))
