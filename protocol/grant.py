"""Signed, challenge-bound auto grants: only the supervisor can let a bridge steer.

A ``supervisor/mode`` message is a grant only if it carries a valid HMAC-SHA256
tag made with the vehicle's grant key (32 random bytes in a file that only the
supervisor and the bridges can read; docs/security.md) over the vehicle id, the
mode, the supervisor's ``seq`` and the ``nonce`` it echoes. The nonce is the
bridge's own challenge: every ``steer/status`` a bridge publishes carries a
fresh random ``nonce``, the supervisor echoes the latest one it received, and
the bridge accepts an auto grant only for a nonce it issued less than
:data:`~rowpilot.protocol.safety.GRANT_MAX_AGE_S` ago, on its own clock. So:

* a process without the key cannot make a grant (any publisher on the network,
  a laptop user, a misconfigured tool);
* a recorded grant cannot be replayed: its nonce is long expired (``rowpilot
  replay`` onto a live vehicle cannot steer it);
* the grant's lifetime is measured by the bridge alone (no clock is shared).

``grant_until`` and ``reason`` are not covered: they are for people and monitors.

Pure: no I/O (the key and the randomness are passed in).
"""

from __future__ import annotations

import hashlib
import hmac
from typing import Final

import msgspec

from rowpilot.protocol.errors import ProtocolError
from rowpilot.protocol.messages import Mode, SteerCommand, SteerStatus, SupervisorMode

__all__ = [
    "GRANT_KEY_BYTES",
    "CommandSigner",
    "GrantKeyError",
    "GrantSigner",
    "StandInSupervisor",
    "grant_tag",
    "parse_grant_key",
    "format_grant_key",
    "command_tag",
    "verify_command",
    "verify_grant",
]

GRANT_KEY_BYTES: Final = 32
TAG_HEX_CHARS: Final = 32  # 128 bits of HMAC-SHA256: forging needs ~2^128 tries
_DOMAIN: Final = b"rowpilot-grant-v1"
_COMMAND_DOMAIN: Final = b"rowpilot-command-v1"


class GrantKeyError(ProtocolError):
    """A grant key file that does not hold a key."""


def parse_grant_key(text: str) -> bytes:
    """The key from a key file's text: 64 hex digits (whitespace and # comments ignored)."""
    lines = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    digits = "".join(lines)
    try:
        key = bytes.fromhex(digits)
    except ValueError as err:
        raise GrantKeyError("a grant key file holds 64 hexadecimal digits") from err
    if len(key) != GRANT_KEY_BYTES:
        raise GrantKeyError(f"a grant key is {GRANT_KEY_BYTES} bytes (64 hex digits), this one {len(key)}")
    return key


def format_grant_key(key: bytes) -> str:
    if len(key) != GRANT_KEY_BYTES:
        raise GrantKeyError(f"a grant key is {GRANT_KEY_BYTES} bytes")
    return "# rowpilot grant key: the supervisor signs auto grants with it, the bridges check them.\n" \
           "# Readable only by the supervisor and the bridges (docs/security.md).\n" + key.hex() + "\n"


def grant_tag(key: bytes, vehicle: str, mode: SupervisorMode) -> str:
    nonce = "-" if mode.nonce is None else str(mode.nonce)
    body = b"|".join((_DOMAIN, vehicle.encode(), mode.mode.value.encode(), str(mode.seq).encode(), nonce.encode()))
    return hmac.new(key, body, hashlib.sha256).hexdigest()[:TAG_HEX_CHARS]


def command_tag(key: bytes, vehicle: str, command: SteerCommand) -> str:
    """The tag of a steer/command: over every field but the stamp (put on the wall
    clock after signing) and the tag itself, the echoed challenge included."""
    body = msgspec.json.encode(msgspec.structs.replace(command, stamp=0.0, sig=""))
    return hmac.new(key, b"|".join((_COMMAND_DOMAIN, vehicle.encode(), body)), hashlib.sha256).hexdigest()[:TAG_HEX_CHARS]


def verify_command(key: bytes, vehicle: str, command: SteerCommand) -> bool:
    if len(command.sig) != TAG_HEX_CHARS:
        return False
    return hmac.compare_digest(command_tag(key, vehicle, command), command.sig)


def verify_grant(key: bytes, vehicle: str, mode: SupervisorMode) -> bool:
    """True when ``mode`` was signed with ``key`` for ``vehicle`` (constant time)."""
    if len(mode.sig) != TAG_HEX_CHARS:
        return False
    return hmac.compare_digest(grant_tag(key, vehicle, mode), mode.sig)


class GrantSigner:
    """What the supervisor signs its ``supervisor/mode`` messages with."""

    def __init__(self, key: bytes, vehicle: str) -> None:
        if len(key) != GRANT_KEY_BYTES:
            raise GrantKeyError(f"a grant key is {GRANT_KEY_BYTES} bytes")
        self._key = key
        self.vehicle = vehicle

    def sign(self, mode: SupervisorMode) -> SupervisorMode:
        return msgspec.structs.replace(mode, sig=grant_tag(self._key, self.vehicle, mode))

    def sign_command(self, command: SteerCommand) -> SteerCommand:
        return msgspec.structs.replace(command, sig=command_tag(self._key, self.vehicle, command))


class _Answerer:
    """Signs with the vehicle's key, answering the bridge's latest challenge
    (:meth:`saw` every steer/status)."""

    def __init__(self, signer: GrantSigner) -> None:
        self.signer = signer
        self.nonce: int | None = None

    def saw(self, status: SteerStatus) -> None:
        if status.nonce is not None:
            self.nonce = status.nonce


class CommandSigner(_Answerer):
    """What the steering service signs its steer/command with. A bridge takes only
    commands signed so and answering a live challenge of its own: no other
    publisher can set the steering target under a genuine grant, and a recorded
    command cannot be replayed."""

    def sign(self, command: SteerCommand) -> SteerCommand:
        return self.signer.sign_command(msgspec.structs.replace(command, nonce=self.nonce))


class StandInSupervisor(_Answerer):
    """Signed supervisor/mode messages for whatever plays the supervisor towards a
    real bridge: a benchmark, a test, the lockstep simulator's standing grant. It
    decides nothing: it is not the supervisor's rules, only its signature."""

    def auto(self, seq: int, now: float, ttl_s: float, reason: str = "") -> SupervisorMode:
        return self.signer.sign(SupervisorMode(stamp=now, mode=Mode.AUTO, reason=reason, grant_until=now + ttl_s,
                                               seq=seq, nonce=self.nonce))

    def manual(self, seq: int, now: float, reason: str = "") -> SupervisorMode:
        return self.signer.sign(SupervisorMode(stamp=now, mode=Mode.MANUAL, reason=reason, seq=seq,
                                               nonce=self.nonce))
