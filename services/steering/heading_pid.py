"""Heading PID of the tracked orchard sprayer: heading error -> direction valve and flow.

Source: Xiong B., Zhang J., Qu F., Fan Z., Wang D., Li W., "Navigation Control System
for Orchard Spraying Machine Based on Beidou Navigation Satellite System",
Transactions of the CSAM, 2017, 48(2): 45-50 (docs/paper-orchard-navigation.md):

* "Steering loop: PID on the error between the desired steering angle θ1 from the
  navigation controller and the angle θ2 measured by the compass", run by the
  ATmega128 steering controller at the compass rate (20 Hz).
* The change of heading equals the steering angle, Δψ = ψ2 - ψ1 = θ, so the loop
  is a heading loop: ψ_target = ψ_at_request + Δψ.
* Steering is by clutches: pulling the LEFT clutch stops the left track and the
  vehicle pivots left about it (heading decreases); two 5/2 valves choose the
  side, a proportional valve sets the air flow (how fast the clutch is pulled,
  hence the turn speed).
* Step test ±10° at walking speed: overshoot 15.3 %, peak time 0.54 s.

The same class runs in the steering service (host-side loop) and in the simulator's
emulator of the ATmega128 controller, so it depends on nothing but the standard
library and :class:`protocol.messages.ValveDirection`.

Conventions. Headings ψ are degrees clockwise from north (the paper's and the
compass's). The PID error is expressed in rowpilot's angle convention, positive
LEFT (counter-clockwise, docs/design.md "Angles"):

    e = wrap(ψ_measured - ψ_target)    in (-180, 180]

so e > 0 means the target lies counter-clockwise of the vehicle (e.g. target 350°,
measured 0° gives e = +10°) and the output u > 0 selects the LEFT valve. Every
difference of headings goes through :func:`wrap_deg` (359° -> 1° is a +2° clockwise
change), the derivative included.

Control law (positional PID, output u in [-limit, +limit] %):

    u = Kp e + I - Kd dφ/dt,     I += Ki e dt (conditionally, see below)

* Derivative on measurement: φ = -ψ is the measured CCW heading, so a new target
  (a new request every 100 ms) causes no derivative kick. The measured rate is
  low-pass filtered (first order, ``derivative_filter_s``): the compass has 0.3°
  RMS noise, which differentiated at 20 Hz would chatter the valves.
* Anti-windup by conditional integration: the integrator does not move when the
  output is saturated and the error would push it further into saturation, nor
  inside the dead band; it is also clamped to ±``integral_limit_pct``.
* Dead band with hysteresis: while |e| <= ``deadband_deg`` both valves are off
  (direction NONE, flow 0): the compass noise must not keep the 5/2 valves
  clicking at 20 Hz and the air pump must not run continuously (paper). The loop
  re-engages only once |e| > ``deadband_deg + hysteresis_deg``.
* Minimum flow: outside the dead band the flow is max(|u|, ``min_flow_pct``): the
  clutch has free travel before its engage point (cable slack, the clutch still
  grips); a flow below it would move the cylinder without changing the turn for a
  long time. Flow is capped at ``limit_pct``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rowpilot.protocol.angles import heading_error_left_deg, wrap_deg, wrap_heading_deg
from rowpilot.protocol.messages import ValveDirection
from rowpilot.services.runtime.config import SteeringConfig

__all__ = [
    "HeadingPid",
    "HeadingPidParams",
    "ValveOutput",
    "heading_error_left_deg",
    "wrap_deg",
    "wrap_heading_deg",
]




@dataclass(frozen=True)
class ValveOutput:
    """What the valves should do: which clutch to pull and the proportional flow."""

    direction: ValveDirection
    flow_pct: float

    @classmethod
    def off(cls) -> ValveOutput:
        """Both 5/2 valves off, no flow: both clutches released, the vehicle goes straight."""
        return cls(ValveDirection.NONE, 0.0)


@dataclass(frozen=True)
class HeadingPidParams:
    """Gains and shaping of the heading loop (units in the names).

    Built by :meth:`from_config` from the vehicle config's ``[steering] heading_*``
    keys, where the defaults and ranges are declared once (services/runtime/config.py
    SteeringConfig): gains fitted in the lockstep simulator (sim/lockstep.py,
    docs/simulation.md "Calibration": a ±10° step at 2 km/h overshoots about 15 % and
    peaks at about 0.55 s, the paper's 15.3 % and 0.54 s), dead band and flow floor
    sized for small corrections (docs/steering.md, "Small corrections"). The integral
    is off by default: the plant is type 1 (heading integrates the turn rate), so a
    steady heading error needs no integrator unless a steady turn disturbance acts.
    """

    kp_pct_per_deg: float
    ki_pct_per_deg_s: float
    kd_pct_s_per_deg: float
    limit_pct: float  # output and flow limit
    integral_limit_pct: float
    deadband_deg: float
    hysteresis_deg: float
    min_flow_pct: float
    derivative_filter_s: float
    max_dt_s: float = 0.25  # a longer gap between compass samples restarts the derivative (not configurable)

    @classmethod
    def from_config(cls, steering: SteeringConfig) -> HeadingPidParams:
        """The ``heading_*`` keys of ``[steering]``; the flow floor is capped at the flow limit."""
        return cls(
            kp_pct_per_deg=steering.heading_kp,
            ki_pct_per_deg_s=steering.heading_ki,
            kd_pct_s_per_deg=steering.heading_kd,
            limit_pct=steering.heading_max_flow_pct,
            integral_limit_pct=steering.heading_integral_limit_pct,
            deadband_deg=steering.heading_deadband_deg,
            hysteresis_deg=steering.heading_hysteresis_deg,
            min_flow_pct=min(steering.heading_min_flow_pct, steering.heading_max_flow_pct),
            derivative_filter_s=steering.heading_derivative_filter_s,
        )

    def __post_init__(self) -> None:
        for name in ("kp_pct_per_deg", "ki_pct_per_deg_s", "kd_pct_s_per_deg", "integral_limit_pct",
                     "deadband_deg", "hysteresis_deg", "min_flow_pct", "derivative_filter_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"HeadingPidParams.{name} must be finite and >= 0, got {value!r}")
        if not 0.0 < self.limit_pct <= 100.0:
            raise ValueError(f"HeadingPidParams.limit_pct must be in (0, 100], got {self.limit_pct!r}")
        if self.min_flow_pct > self.limit_pct:
            raise ValueError("HeadingPidParams.min_flow_pct must not exceed limit_pct")
        if not (math.isfinite(self.max_dt_s) and self.max_dt_s > 0.0):
            raise ValueError(f"HeadingPidParams.max_dt_s must be positive, got {self.max_dt_s!r}")


class HeadingPid:
    """Positional PID on the wrapped heading error; one instance per control loop.

    Call :meth:`update` once per compass sample with the time since the previous
    one; :meth:`reset` whenever the loop is (re)engaged.
    """

    def __init__(self, params: HeadingPidParams) -> None:
        self._params = params
        self.reset()

    @property
    def params(self) -> HeadingPidParams:
        return self._params

    @property
    def integral_pct(self) -> float:
        """The integrator's contribution to the output (%)."""
        return self._integral_pct

    @property
    def last_error_deg(self) -> float:
        """The last heading error (positive left), 0 before the first update."""
        return self._last_error_deg

    @property
    def last_output_pct(self) -> float:
        """The last saturated PID output u (positive left), before dead band and flow shaping."""
        return self._last_output_pct

    def reset(self) -> None:
        """Forget the integrator, the derivative history and the dead-band state."""
        self._integral_pct = 0.0
        self._previous_heading_deg: float | None = None
        self._rate_left_degps = 0.0
        self._active = False
        self._last_error_deg = 0.0
        self._last_output_pct = 0.0

    def update(self, target_heading_deg: float, measured_heading_deg: float, dt_s: float) -> ValveOutput:
        """One loop step: the valve command for this compass sample.

        ``dt_s`` is the time since the previous update (ignored on the first one).
        """
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be positive and finite, got {dt_s!r}")
        p = self._params
        error_deg = heading_error_left_deg(target_heading_deg, measured_heading_deg)
        rate_left_degps = self._measured_rate_left_degps(measured_heading_deg, dt_s)
        dt_int_s = min(dt_s, p.max_dt_s)

        proportional = p.kp_pct_per_deg * error_deg
        derivative = -p.kd_pct_s_per_deg * rate_left_degps  # on measurement: no kick on a new target
        self._active = self._engaged(abs(error_deg))
        if self._active:
            self._integrate(error_deg, proportional + derivative, dt_int_s)
        output = _clamp(proportional + self._integral_pct + derivative, p.limit_pct)
        self._last_error_deg = error_deg
        self._last_output_pct = output
        return self._valves(output)

    # -- steps of update ---------------------------------------------------------------

    def _measured_rate_left_degps(self, measured_heading_deg: float, dt_s: float) -> float:
        """Filtered CCW rate of the measured heading (deg/s); 0 after a reset or a gap."""
        previous = self._previous_heading_deg
        self._previous_heading_deg = measured_heading_deg
        if previous is None or dt_s > self._params.max_dt_s:
            self._rate_left_degps = 0.0
            return 0.0
        raw = wrap_deg(previous - measured_heading_deg) / dt_s  # heading decreasing = turning left
        alpha = dt_s / (self._params.derivative_filter_s + dt_s)
        self._rate_left_degps += alpha * (raw - self._rate_left_degps)
        return self._rate_left_degps

    def _engaged(self, abs_error_deg: float) -> bool:
        """Dead band with hysteresis: release at <= deadband, engage above deadband + hysteresis."""
        p = self._params
        if self._active:
            return abs_error_deg > p.deadband_deg
        return abs_error_deg > p.deadband_deg + p.hysteresis_deg

    def _integrate(self, error_deg: float, other_terms_pct: float, dt_s: float) -> None:
        """Conditional integration: hold the integrator when it would deepen saturation."""
        p = self._params
        candidate = _clamp(self._integral_pct + p.ki_pct_per_deg_s * error_deg * dt_s, p.integral_limit_pct)
        unsaturated = other_terms_pct + candidate
        if abs(unsaturated) > p.limit_pct and unsaturated * error_deg > 0.0:
            return
        self._integral_pct = candidate

    def _valves(self, output_pct: float) -> ValveOutput:
        if not self._active or output_pct == 0.0:
            return ValveOutput.off()
        direction = ValveDirection.LEFT if output_pct > 0.0 else ValveDirection.RIGHT
        flow = min(self._params.limit_pct, max(abs(output_pct), self._params.min_flow_pct))
        return ValveOutput(direction, flow)


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))
