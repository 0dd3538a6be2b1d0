"""One realistic example of every message type (test data)."""

from __future__ import annotations

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import Signal

STAMP = 1_765_000_000.25

EXAMPLES: dict[Signal, object] = {
    Signal.GNSS_FIX: m.GnssFix(stamp=STAMP, lat_deg=39.95123456789, lon_deg=116.30123456789, alt_m=52.3,
                               quality=4, sats=18, hdop=0.7, east_m=12.345, north_m=-3.21, up_m=0.02,
                               speed_mps=0.556, course_deg=359.5, utc_tod_s=3600.5, diff_age_s=1.0,
                               sigma_east_m=0.008, sigma_north_m=0.009, sigma_up_m=0.015),
    Signal.GNSS_SKY: m.GnssSky(stamp=STAMP, utc_tod_s=3600.5, sats_in_view=22, sats_used=18, fix_type=3, pdop=1.3,
                               hdop=0.7, vdop=1.1, satellites=(m.SkySatellite(system="GP", svid=12, elevation_deg=42,
                                                                               azimuth_deg=207, snr_dbhz=44, used=True),)),
    Signal.GNSS_RTCM: m.RtcmFrames(stamp=STAMP, source="ntrip", seq=3,
                                   frames=(bytes.fromhex("d300133ed00000000000000000000000000000000000f24bf4"),)),
    Signal.GNSS_CORRECTIONS: m.GnssCorrections(stamp=STAMP, source="ntrip", state="streaming", connected=True,
                                               caster="127.0.0.1:2101", mountpoint="FARM0", age_s=0.4,
                                               bytes_per_s=812.0, frames=120, message_types={"1005": 12, "1077": 108},
                                               gga_sent=12),
    Signal.GNSS_HEADING: m.GnssHeading(stamp=STAMP, heading_deg=90.25, quality=4, pitch_deg=-1.5,
                                       baseline_m=1.2, source="HDT"),
    Signal.COMPASS_ATTITUDE: m.CompassAttitude(stamp=STAMP, heading_deg=271.3, pitch_deg=2.1, roll_deg=-3.4,
                                               declination_deg=-6.5, mount_offset_deg=0.5),
    Signal.NAV_STATE: m.NavState(stamp=STAMP, xte_m=-0.021, heading_error_deg=1.2, segment=2, progress=0.4,
                                 done=False, segment_kind="row", row=1, distance_to_turn_m=40.0,
                                 controller="rowpilot"),
    Signal.NAV_STEER_REQUEST: m.SteerRequest(stamp=STAMP, angle_deg=-3.5, rate_radps=0.4,
                                             controller="rowpilot", curvature_1pm=0.0),
    Signal.NAV_EVENTS: m.NavEvent(stamp=STAMP, kind=m.NavEventKind.ROW_STARTED, segment=2, row=1),
    Signal.SUPERVISOR_LINE_SHIFT: m.LineShift(stamp=STAMP, action=m.NudgeAction.SHIFT, offset_m=0.05, total_m=0.05,
                                 requester="laptop"),
    Signal.NAV_PLAN: m.NavPlan(stamp=STAMP, mission_id="orchard-3rows",
                               segments=[m.PlanSegment(kind="row", row=0, points=[(0.0, 0.0), (0.0, 70.0)])]),
    Signal.STEER_COMMAND: m.SteerCommand(stamp=STAMP, kind=m.VehicleKind.WHEELED, mode=m.Mode.AUTO,
                                         target_angle_deg=12.5, rate_radps=0.576, seq=7),
    Signal.STEER_STATUS: m.SteerStatus(stamp=STAMP, mode=m.Mode.MANUAL, wheel_angle_deg=-0.4, torque_mv=120.0,
                                       motor_current_a=3.2, board_temp_c=41.0, supply_v=12.8,
                                       clutch_closed=False, faults=["comms_timeout"], counter=3),
    Signal.SUPERVISOR_MODE: m.SupervisorMode(stamp=STAMP, mode=m.Mode.AUTO, reason="engaged by operator",
                                             grant_until=STAMP + 0.2, seq=42),
    Signal.SUPERVISOR_ALARM: m.SupervisorAlarm(stamp=STAMP, code="TORQUE_OVERRIDE", severity=m.Severity.WARNING,
                                               message="driver torque 950 mV beyond 800 mV", active=True,
                                               latched=True),
    Signal.SUPERVISOR_ENGAGE: m.EngageRequest(mode=m.Mode.AUTO, requester="laptop"),
    Signal.SUPERVISOR_NUDGE: m.NudgeRequest(action=m.NudgeAction.SHIFT, offset_m=0.05, requester="laptop"),
    Signal.SUPERVISOR_EVENTS: m.SupervisorEvent(stamp=STAMP, kind="mode", detail={"from": "manual", "to": "auto"}),
    Signal.SIM_TRUTH: m.SimTruth(stamp=STAMP, east_m=1.0, north_m=2.0, heading_deg=0.5, speed_mps=0.55,
                                 xte_m=0.01, sim_time_s=10.0),
    Signal.SIM_DEVICES: m.SimDevices(stamp=STAMP, devices=[m.DeviceInfo(device="gnss", protocol="nmea",
                                                                        path="/dev/pts/5")]),
    Signal.SIM_CONTROL: m.SimControl(stamp=STAMP, gnss_quality=5, driver_torque_nm=12.0),
}

OTHER_EXAMPLES: list[object] = [
    m.EngageReply(accepted=False, reason="no RTK fixed position", mode=m.Mode.MANUAL),
    m.Diagnostics(stamp=STAMP, service="gnss", uptime_s=12.0, rates_hz={"gnss/fix": 10.0},
                  drops={"x": 1}, decode_errors={"nmea": 2}, counters={"sentences": 120}),
    m.SteerCommand(stamp=STAMP, kind=m.VehicleKind.TRACKED, mode=m.Mode.AUTO, target_angle_deg=-4.0,
                   valve_direction=m.ValveDirection.RIGHT, valve_flow_pct=35.0),
]
