"""Run identity: a fresh random id, agreed at the handshake, that every state packet carries.

Each station draws a random *nonce* for the run (16 bytes from :func:`secrets.token_bytes`)
and sends it in every ``hello``; the run id is the first 8 bytes of
``sha256("teleop-run" || nonce_master || nonce_slave)`` read as an unsigned 64-bit
integer, so both sides contribute and neither alone chooses it. A packet whose ``run``
field is not the run id (one captured in another run and replayed) is rejected by the
codec with reason ``"run"``.

:class:`HelloState` is the handshake's bookkeeping, kept apart from the transport: it
adopts the first peer ``hello`` with the right fingerprint and a well-formed nonce and
ignores (logs) every other one, so a stranger's or a stale ``hello`` never aborts a run;
the station keeps waiting for the right peer until its start-up timeout.

The in-process runner has no handshake: it gives both nodes :func:`new_run_id` (random
too). The run id is never written into a logged message (only the log's metadata and
the station's report), so lockstep logs stay identical between runs.
"""

from __future__ import annotations

import hashlib
import logging
import secrets
from dataclasses import dataclass, field
from typing import Any

__all__ = ["NONCE_BYTES", "HelloState", "new_nonce", "new_run_id", "run_id_of"]

log = logging.getLogger(__name__)

#: Length of each station's nonce [bytes].
NONCE_BYTES = 16


def new_nonce() -> bytes:
    """A fresh random nonce for one station's run."""
    return secrets.token_bytes(NONCE_BYTES)


def run_id_of(master_nonce: bytes, slave_nonce: bytes) -> int:
    """The run id both stations derive from their nonces (in role order), a u64."""
    h = hashlib.sha256(b"teleop-run" + master_nonce + slave_nonce).digest()
    return int.from_bytes(h[:8], "big")


def new_run_id() -> int:
    """A random run id for a run without a handshake (the in-process runner)."""
    return run_id_of(new_nonce(), new_nonce())


def _is_nonce(x: Any) -> bool:
    return isinstance(x, bytes) and len(x) == NONCE_BYTES


@dataclass
class HelloState:
    """One station's side of the handshake.

    Args:
        role: ``"master"`` or ``"slave"``.
        fingerprint: hash of the scenario both must run.
    """

    role: str
    fingerprint: str
    nonce: bytes = field(default_factory=new_nonce)
    peer_nonce: bytes | None = None
    peer_heard_us: bool = False
    ignored: int = 0

    def hello_fields(self) -> dict[str, Any]:
        """Fields of this station's ``hello``: fingerprint, nonce, the peer nonce heard."""
        return {"fingerprint": self.fingerprint, "nonce": self.nonce, "heard": self.peer_nonce}

    def on_hello(self, msg: dict[str, Any]) -> bool:
        """Takes one peer ``hello``; True when it was the first one adopted (answer at once).

        A ``hello`` with another fingerprint, a malformed nonce, or a nonce other than the
        adopted one is logged and ignored.
        """
        nonce = msg.get("nonce")
        if msg.get("fingerprint") != self.fingerprint:
            self._ignore(f"fingerprint {msg.get('fingerprint')!r} != {self.fingerprint!r} (another scenario)")
            return False
        if not _is_nonce(nonce):
            self._ignore("no valid nonce")
            return False
        first = False
        if self.peer_nonce is None:
            self.peer_nonce = nonce
            first = True
        elif nonce != self.peer_nonce:
            self._ignore("a second peer nonce (another station answered first)")
            return False
        if msg.get("heard") == self.nonce:
            self.peer_heard_us = True
        return first

    def _ignore(self, why: str) -> None:
        self.ignored += 1
        if self.ignored <= 10 or self.ignored % 1000 == 0:
            log.warning("%s: ignored a hello (%d so far): %s", self.role, self.ignored, why)

    @property
    def done(self) -> bool:
        """Both sides heard each other's nonce."""
        return self.peer_nonce is not None and self.peer_heard_us

    @property
    def run_id(self) -> int:
        """The agreed run id (only once :attr:`done`)."""
        assert self.peer_nonce is not None
        if self.role == "master":
            return run_id_of(self.nonce, self.peer_nonce)
        return run_id_of(self.peer_nonce, self.nonce)
