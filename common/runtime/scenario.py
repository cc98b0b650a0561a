"""Loading a scenario the way a station does: structure, then the channel's checks.

:func:`load_scenario` and :func:`scenario_from_dict` are what every entry point calls:
the typed config of :mod:`teleop.common.scenario.config` (types, ranges, cross-table
structure) followed by :func:`teleop.channel.checks.check_channel` (delay and loss
models, the scheme and its stability certificate). The config layer never imports the
channel; this runtime layer composes the two.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from teleop.channel.checks import check_channel
from teleop.common.errors import ConfigError
from teleop.common.scenario.config import Scenario, parse_scenario, read_scenario

__all__ = ["load_scenario", "scenario_from_dict"]


def scenario_from_dict(data: Mapping[str, Any], *, source: str = "",
                       base_dir: str | Path = ".") -> Scenario:
    """Builds and fully validates a :class:`Scenario` from parsed TOML.

    Raises:
        ConfigError: naming the dotted key of the first problem.
    """
    with _as_config_error("scenario"):
        sc = parse_scenario(data, source=source, base_dir=base_dir)
        check_channel(sc)
    return sc


def load_scenario(path: str | Path | None = None,
                  overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Loads a scenario file (or the built-in defaults when ``path`` is None) plus
    ``KEY=VALUE`` overrides, and validates it entirely.

    Raises:
        ConfigError: unreadable file, TOML syntax error, or any invalid value.
    """
    with _as_config_error(str(path) if path is not None else "scenario"):
        sc = read_scenario(path, overrides)
        check_channel(sc)
    return sc


@contextmanager
def _as_config_error(where: str) -> Iterator[None]:
    """Any exception while loading becomes one ConfigError naming ``where`` (a bug in
    a model's check must still end in "exit 2 with a message", not a traceback)."""
    try:
        yield
    except ConfigError:
        raise
    except RecursionError:
        raise ConfigError(where, "nested too deep") from None
    except Exception as exc:  # noqa: BLE001  (the point: nothing else escapes)
        raise ConfigError(where, f"cannot load: {type(exc).__name__}: {exc}") from exc
