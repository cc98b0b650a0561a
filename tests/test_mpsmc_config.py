"""MPSMCConfig validation and the comparison-variant registry."""

from __future__ import annotations

import dataclasses

import pytest
from teleop.common.control.mpsmc import VARIANTS, MPSMCConfig
from teleop.common.errors import ConfigError


def test_defaults_are_valid_and_frozen():
    cfg = MPSMCConfig()
    assert cfg.dt == 0.004 and cfg.manifold == "joint" and cfg.k1 == 15.0 and cfg.k2 == 50.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.dt = 0.001  # type: ignore[misc]


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"manifold": "cartesian"}, "manifold"),
        ({"smc_law": "sign"}, "smc_law"),
        ({"k1": -1.0}, "k1"),
        ({"k2": (1.0, float("inf"))}, "k2"),
        ({"unit_eps": 0.0}, "unit_eps"),
        ({"delay_steps": -1}, "delay_steps"),
        ({"delay_steps": 1.5}, "delay_steps"),
        ({"predict_delay": True}, "predict_delay"),  # needs delay_steps > 0
        ({"qp_solver": ""}, "qp_solver"),
        ({"qp_regularization": -1e-3}, "qp_regularization"),
        ({"fallback_damping": -2.0}, "fallback_damping"),
        ({"lower_task_damping": float("nan")}, "lower_task_damping"),
        ({"pinv_rcond": 1.0}, "pinv_rcond"),
        ({"ism": 0}, "ism"),  # not a bool
        # the joint manifold (3.46) is integral and adapted by construction
        ({"manifold": "joint", "ism": False}, "ism"),
        ({"manifold": "joint", "null_space_sliding": False}, "null_space_sliding"),
        ({"manifold": "joint", "adaptation": False}, "adaptation"),
    ],
)
def test_bad_values_name_the_key(kwargs, key):
    with pytest.raises(ConfigError) as exc:
        MPSMCConfig(**kwargs)
    assert exc.value.key == key


def test_per_joint_gains_become_tuples():
    cfg = MPSMCConfig(k1=[1, 2, 3], k2=5)
    assert cfg.k1 == (1.0, 2.0, 3.0) and cfg.k2 == 5.0


def test_variants_registry():
    base = MPSMCConfig()
    imp = base.with_variant("impedance")
    assert not imp.sliding and imp.manifold == "task"
    assert base.with_variant("mpsmc-no-ism").ism is False
    assert base.with_variant("mpsmc-no-null-space").null_space_sliding is False
    for name in VARIANTS:  # every registered variant is a valid config
        assert isinstance(base.with_variant(name), MPSMCConfig)
    with pytest.raises(ConfigError, match="known") as exc:
        base.with_variant("mpsmc-turbo")
    assert "mpsmc-no-ism" in str(exc.value)
