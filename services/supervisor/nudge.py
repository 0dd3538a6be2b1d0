"""The supervisor's checks on nudges (pure): shifting the active line sideways.

An operator asks ``supervisor/nudge`` (a query, like ``supervisor/engage``) to
shift the line by ``offset_m`` (+ left of the direction of travel) to correct
GNSS drift between days, or to return to the line as planned. The supervisor
accepts a nudge only within limits and publishes it on ``supervisor/line_shift``; the
navigator applies it to the whole mission, stores it with the mission file and
shows it in ``nav/state`` (docs/planning.md, "Nudge").

Rules (:class:`NudgeGate`):

* the offset is a finite number, not zero, at most ``max_step_m`` (0.5 m);
* the sum of the shifts since the last return stays within ``max_total_m`` (2 m);
* in auto a step (a shift, or a return by the whole sum) is at most half the
  safe distance (0.15 m in the orchard): the cross-track error jumps by the
  step, and a larger jump would trip the safe distance or swerve; larger
  corrections are made in manual, or in steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rowpilot.protocol.messages import Mode, LineShift, NudgeAction, NudgeReply, NudgeRequest
from rowpilot.services.runtime.config import VehicleConfig

__all__ = ["NudgeGate", "NudgeLimits"]


@dataclass(frozen=True)
class NudgeLimits:
    max_step_m: float = 0.5
    max_total_m: float = 2.0
    max_step_in_auto_m: float = 0.15  # half the safe distance

    @classmethod
    def from_config(cls, cfg: VehicleConfig) -> NudgeLimits:
        return cls(max_step_in_auto_m=0.5 * cfg.supervisor.safe_distance_m)


class NudgeGate:
    """Decides on each nudge request; keeps the sum of the accepted shifts."""

    def __init__(self, limits: NudgeLimits, total_m: float = 0.0) -> None:
        self.limits = limits
        self.total_m = total_m

    def request(self, req: NudgeRequest, mode: Mode, now: float) -> tuple[NudgeReply, LineShift | None]:
        lim = self.limits
        auto = Mode(mode) is Mode.AUTO

        def refuse(reason: str) -> tuple[NudgeReply, None]:
            return NudgeReply(accepted=False, reason=reason, total_m=self.total_m), None

        if req.action is NudgeAction.RETURN:
            if auto and abs(self.total_m) > lim.max_step_in_auto_m + 1e-9:
                return refuse(f"return of {self.total_m:+.3f} m refused in auto (at most "
                              f"{lim.max_step_in_auto_m:.3f} m at once): return in manual, or nudge back in steps")
            step, self.total_m = -self.total_m, 0.0
            return (NudgeReply(accepted=True, reason="returned to the planned line", total_m=0.0),
                    LineShift(stamp=now, action=NudgeAction.RETURN, offset_m=step, total_m=0.0,
                             requester=req.requester))
        offset = req.offset_m
        if not math.isfinite(offset) or offset == 0.0:
            return refuse(f"offset_m = {offset!r}: a finite, non-zero shift in metres (+ left) is needed")
        if abs(offset) > lim.max_step_m:
            return refuse(f"offset {offset:+.3f} m beyond the {lim.max_step_m:.2f} m limit of one nudge")
        if abs(self.total_m + offset) > lim.max_total_m + 1e-9:
            return refuse(f"the line would be {self.total_m + offset:+.3f} m off the plan, beyond the "
                          f"{lim.max_total_m:.2f} m limit: return first")
        if auto and abs(offset) > lim.max_step_in_auto_m + 1e-9:
            return refuse(f"offset {offset:+.3f} m refused in auto (at most {lim.max_step_in_auto_m:.3f} m at once, "
                          "half the safe distance)")
        self.total_m += offset
        return (NudgeReply(accepted=True, reason=f"line shifted {offset:+.3f} m", total_m=self.total_m),
                LineShift(stamp=now, action=NudgeAction.SHIFT, offset_m=offset, total_m=self.total_m,
                         requester=req.requester))
