"""The safety limits, each named once, and the one grace boundary.

Every module that applies one of these rules imports it from here; derived
values are computed from the limit they follow, never written again as a literal.
See docs/design.md "Safety rules" and docs/safety.md.

Pure: no I/O.
"""

from __future__ import annotations

from typing import Final

__all__ = [
    "COMMAND_TIMEOUT_MAX_S",
    "GRANT_MAX_AGE_S",
    "STEERING_LINK_TIMEOUT_S",
    "within_grace",
]

STEERING_LINK_TIMEOUT_S: Final = 0.2
"""Both steering controllers leave auto when no host frame arrives for more than
200 ms: the wheeled ECU (docs/paper-wheeled-steering.md "CAN protocol") and the
tracked sprayer's controller, whose RS232 protocol rowpilot defines with the same
timeout (docs/protocol-rs232.md). The supervisor's steer/status deadline is the
same figure by default."""

GRANT_MAX_AGE_S: Final = STEERING_LINK_TIMEOUT_S
"""A bridge sends auto only under a supervisor grant it received less than this
ago: a silent supervisor ends auto no later than the device's own timeout would."""

COMMAND_TIMEOUT_MAX_S: Final = STEERING_LINK_TIMEOUT_S
"""The longest a bridge may keep sending the last steer/command: never longer than
the device itself would hold it."""


def within_grace(since: float | None, now: float, grace_s: float) -> bool:
    """True while a condition that began at ``since`` is still tolerated at ``now``.

    The one boundary for every grace period (the RTK float grace in the navigator
    and the supervisor, the low-speed grace): tolerated while ``now - since <
    grace_s``, so a grace of 0 tolerates nothing and at exactly ``grace_s`` the rule
    trips. ``since`` None (the condition is not present) is not "within" a grace.
    """
    return since is not None and now - since < grace_s
