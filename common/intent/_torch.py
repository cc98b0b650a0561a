"""Import torch or say plainly how to get it (the ``intent`` extra)."""

from __future__ import annotations

from types import ModuleType

from ..errors import TeleopError

INSTALL_HINT = (
    "torch is not installed; chapter-6 intention estimation needs its CPU build: "
    "`.venv/bin/pip install torch==2.13.0` (or `pip install -e '.[intent]'`; ./dev installs it)"
)


class TorchMissing(TeleopError, ImportError):
    """torch is needed for this part and is not installed."""


def require_torch() -> ModuleType:
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise TorchMissing(INSTALL_HINT) from exc
    return torch
