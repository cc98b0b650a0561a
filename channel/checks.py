"""What the channel checks of a scenario before anything starts.

The scenario config (:mod:`teleop.common.scenario.config`) checks structure only; the
delay and loss models of each direction and the stability scheme validate their own
tables here, by building themselves once, so an unknown model, scheme, missing trace
file or an unsafe ``llewellyn`` tuning fails with the dotted key before any process,
session or file is opened.
"""

from __future__ import annotations

from pathlib import Path

from teleop.channel.delay import make_delay_model
from teleop.channel.loss import make_loss_model
from teleop.channel.schemes import make_scheme
from teleop.common.scenario.config import Scenario

__all__ = ["DIRECTIONS", "check_channel"]

#: the channel's two directions, as named under ``[channel]``
DIRECTIONS = ("master_to_slave", "slave_to_master")


def check_channel(sc: Scenario) -> None:
    """Builds every channel model and the scheme of ``sc`` once.

    Raises:
        ConfigError: naming the key of the first model or scheme that refuses its table.
    """
    for direction in DIRECTIONS:
        d = getattr(sc.channel, direction)
        make_delay_model(d.delay, seed=0, key=f"channel.{direction}.delay", base_dir=Path(sc.base_dir))
        make_loss_model(d.loss, seed=0, key=f"channel.{direction}.loss")
    make_scheme(sc)  # raises ConfigError for an unknown scheme or an unsafe tuning
