"""The rowpilot key space, built and validated here and nowhere else.

Every key is ``rowpilot/<vehicle>/<domain>/<signal>`` (docs/design.md, "Key space").
Services never format key strings themselves: they ask :class:`KeySpace` for one,
so a typo is a Python error at import time rather than a silent empty subscription.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

from rowpilot.protocol.errors import InvalidKeyError

ROOT = "rowpilot"

# Zenoh key-expression metacharacters (and '/', the chunk separator) may not
# appear in a vehicle id, or "rowpilot/<id>/**" would match other vehicles.
_FORBIDDEN_CHARS = frozenset("*$/?#")
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
MAX_VEHICLE_ID_LEN = 64


class Signal(enum.Enum):
    """Every (domain, signal) pair of the design's key table.

    ``health/<service>`` and ``diag/<service>`` are per service and built with
    :meth:`KeySpace.health` / :meth:`KeySpace.diagnostics`.
    """

    GNSS_FIX = ("gnss", "fix")
    GNSS_HEADING = ("gnss", "heading")
    GNSS_SKY = ("gnss", "sky")
    GNSS_RTCM = ("gnss", "rtcm")
    GNSS_CORRECTIONS = ("gnss", "corrections")
    COMPASS_ATTITUDE = ("compass", "attitude")
    NAV_STATE = ("nav", "state")
    NAV_STEER_REQUEST = ("nav", "steer_request")
    NAV_EVENTS = ("nav", "events")
    NAV_PLAN = ("nav", "plan")
    SUPERVISOR_LINE_SHIFT = ("supervisor", "line_shift")
    STEER_COMMAND = ("steer", "command")
    STEER_STATUS = ("steer", "status")
    SUPERVISOR_MODE = ("supervisor", "mode")
    SUPERVISOR_ALARM = ("supervisor", "alarm")
    SUPERVISOR_ENGAGE = ("supervisor", "engage")
    SUPERVISOR_NUDGE = ("supervisor", "nudge")
    SUPERVISOR_EVENTS = ("supervisor", "events")
    SIM_TRUTH = ("sim", "truth")
    SIM_DEVICES = ("sim", "devices")
    SIM_CONTROL = ("sim", "control")

    @property
    def domain(self) -> str:
        return self.value[0]

    @property
    def signal(self) -> str:
        return self.value[1]

    @property
    def path(self) -> str:
        """``"<domain>/<signal>"``, the part after the vehicle id."""
        return f"{self.value[0]}/{self.value[1]}"


_BY_PATH = {s.path: s for s in Signal}


def validate_vehicle_id(vehicle: str) -> str:
    """Return ``vehicle`` if it is a valid id, else raise :class:`InvalidKeyError`."""
    if not isinstance(vehicle, str) or not vehicle:
        raise InvalidKeyError("vehicle id must be a non-empty string")
    bad = sorted(set(vehicle) & _FORBIDDEN_CHARS)
    if bad:
        raise InvalidKeyError(f"vehicle id {vehicle!r} contains forbidden character(s) {''.join(bad)!r}")
    if len(vehicle) > MAX_VEHICLE_ID_LEN:
        raise InvalidKeyError(f"vehicle id {vehicle!r} is longer than {MAX_VEHICLE_ID_LEN} characters")
    if not _CHUNK_RE.match(vehicle):
        raise InvalidKeyError(
            f"vehicle id {vehicle!r} may only contain letters, digits, '_', '.', '-'"
        )
    return vehicle


def validate_chunk(chunk: str, what: str) -> str:
    """Validate one key chunk (a service name, for instance)."""
    if not isinstance(chunk, str) or not _CHUNK_RE.match(chunk):
        raise InvalidKeyError(f"{what} {chunk!r} must be non-empty and use only letters, digits, '_', '.', '-'")
    return chunk


@dataclass(frozen=True)
class ParsedKey:
    vehicle: str
    domain: str
    signal: str

    @property
    def known(self) -> Signal | None:
        return _BY_PATH.get(f"{self.domain}/{self.signal}")


def parse_key(key: str) -> ParsedKey:
    """Split a concrete key ``rowpilot/<vehicle>/<domain>/<signal>``."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT:
        raise InvalidKeyError(f"key {key!r} is not of the form {ROOT}/<vehicle>/<domain>/<signal>")
    _, vehicle, domain, signal = parts
    validate_vehicle_id(vehicle)
    validate_chunk(domain, "domain")
    validate_chunk(signal, "signal")
    return ParsedKey(vehicle, domain, signal)


@dataclass(frozen=True)
class KeySpace:
    """The keys of one vehicle."""

    vehicle: str

    def __post_init__(self) -> None:
        validate_vehicle_id(self.vehicle)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.vehicle}"

    def key(self, signal: Signal) -> str:
        return f"{self.prefix}/{signal.path}"

    def health(self, service: str) -> str:
        """Liveliness token key of one service."""
        return f"{self.prefix}/health/{validate_chunk(service, 'service name')}"

    def health_all(self) -> str:
        return f"{self.prefix}/health/*"

    def diagnostics(self, service: str) -> str:
        """Once-a-second diagnostics of one service."""
        return f"{self.prefix}/diag/{validate_chunk(service, 'service name')}"

    def diagnostics_all(self) -> str:
        return f"{self.prefix}/diag/*"

    def everything(self) -> str:
        return f"{self.prefix}/**"


def all_vehicles() -> str:
    """Key expression matching every rowpilot key of every vehicle."""
    return f"{ROOT}/**"


def signal_of(key: str) -> Signal | None:
    """The :class:`Signal` of a concrete key, or None for health/diag/unknown keys."""
    return parse_key(key).known


def keyexpr_intersects(a: str, b: str) -> bool:
    """Whether two key expressions can match a common key (Zenoh semantics for
    ``*`` = exactly one chunk and ``**`` = zero or more chunks; ``$*`` sub-chunk
    wildcards are not supported). Used by the in-process fake bus and tools;
    Zenoh itself does the matching on the real bus."""
    return _intersect(tuple(a.split("/")), tuple(b.split("/")))


def _intersect(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a and not b:
        return True
    if a and a[0] == "**":
        return _intersect(a[1:], b) or (bool(b) and _intersect(a, b[1:]))
    if b and b[0] == "**":
        return _intersect(a, b[1:]) or (bool(a) and _intersect(a[1:], b))
    if not a or not b:
        return False
    if a[0] == "*" or b[0] == "*" or a[0] == b[0]:
        return _intersect(a[1:], b[1:])
    return False
