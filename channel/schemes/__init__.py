"""Stability schemes at the channel, chosen by name in ``[scheme] name = ...``.

Registry: ``none`` (plain three-plus-one channels), ``llewellyn`` (Llewellyn-tuned
impedances with force-feedback filtering, Sec. 4.4), and ``tdp`` (time-domain
passivity, Sec. 4.6). See :mod:`teleop.channel.schemes.base`.
"""

from __future__ import annotations

from typing import Any

from teleop.channel.schemes.base import Scheme
from teleop.channel.schemes.llewellyn import LlewellynScheme
from teleop.channel.schemes.none import NoScheme
from teleop.channel.schemes.tdp import TdpScheme
from teleop.common.errors import ConfigError

__all__ = ["SCHEMES", "Scheme", "make_scheme"]

#: name -> scheme class (each has ``from_config(table, scenario)``)
SCHEMES: dict[str, Any] = {"none": NoScheme, "llewellyn": LlewellynScheme, "tdp": TdpScheme}


def make_scheme(scenario: Any) -> Scheme:
    """Builds the scheme a scenario names.

    Raises:
        ConfigError: unknown name (the message lists the known ones), bad keys, or a
            tuning the scheme refuses.
    """
    table = scenario.scheme
    name = table.get("name")
    if not isinstance(name, str) or name not in SCHEMES:
        raise ConfigError("scheme.name", f"unknown scheme {name!r}; known: {', '.join(sorted(SCHEMES))}")
    return SCHEMES[name].from_config(table, scenario)
