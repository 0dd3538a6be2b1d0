"""Compass service core (pure): heading corrections and the TCM start-up sequence.

Corrections (docs/design.md compass/attitude; the orchard sprayer's PNI TCM5):
``true = magnetic + mount_offset + declination`` where the mounting offset is the
angle from the vehicle's forward axis to the compass's, and the declination is
east-positive. A device that already reports true heading (NMEA HDT, or HDG with
its own variation field) gets the mounting offset only.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from rowpilot.protocol import compass_tcm as tcm
from rowpilot.protocol.angles import wrap_heading_deg
from rowpilot.protocol.messages import CompassAttitude
from rowpilot.protocol.nmea import HdgMessage, HdtMessage




@dataclass(frozen=True)
class AttitudeParams:
    mount_offset_deg: float = 0.0
    declination_deg: float = 0.0


def attitude_from_tcm(data: tcm.CompassData, params: AttitudeParams, stamp: float) -> CompassAttitude:
    """A TCM kDataResp (magnetic heading) as a corrected compass/attitude."""
    heading = wrap_heading_deg(data.heading_deg + params.mount_offset_deg + params.declination_deg)
    return CompassAttitude(
        stamp=stamp, heading_deg=heading, pitch_deg=data.pitch_deg, roll_deg=data.roll_deg,
        reference="true", declination_deg=params.declination_deg, mount_offset_deg=params.mount_offset_deg,
        heading_status=int(data.heading_status) if data.heading_status is not None else None, source="tcm",
    )


def attitude_from_nmea(msg: HdtMessage | HdgMessage, params: AttitudeParams, stamp: float) -> CompassAttitude:
    """An NMEA heading sentence as a corrected compass/attitude (no pitch/roll)."""
    if isinstance(msg, HdtMessage):
        return CompassAttitude(stamp=stamp, heading_deg=wrap_heading_deg(msg.heading_deg + params.mount_offset_deg),
                               reference="true", declination_deg=0.0, mount_offset_deg=params.mount_offset_deg,
                               source="nmea-hdt")
    true_heading = msg.true_heading_deg
    if true_heading is not None:  # the device's own variation field wins over the config
        return CompassAttitude(stamp=stamp, heading_deg=wrap_heading_deg(true_heading + params.mount_offset_deg),
                               reference="true", declination_deg=msg.variation_deg or 0.0,
                               mount_offset_deg=params.mount_offset_deg, source="nmea-hdg")
    heading = wrap_heading_deg(msg.magnetic_heading_deg + params.mount_offset_deg + params.declination_deg)
    return CompassAttitude(stamp=stamp, heading_deg=heading, reference="true",
                           declination_deg=params.declination_deg, mount_offset_deg=params.mount_offset_deg,
                           source="nmea-hdg")


class StartupState(enum.Enum):
    CONFIGURING = "configuring"
    STREAMING = "streaming"


@dataclass(frozen=True)
class StartupParams:
    reply_timeout_s: float = 0.5
    retries: int = 3
    # No kDataResp this long after kStartContinuousMode: the unit may read the
    # acquisition-mode flag the other way round (docs/compass-tcm.md), so the
    # sequence is run again with the other value.
    data_timeout_s: float = 1.5


@dataclass
class TcmStartup:
    """Send the configuration frames one by one, waiting for each reply.

    Time is passed in; ``start``, ``on_frame`` and ``poll`` return the bytes to
    write to the device. A step whose reply never comes is retried, then skipped
    (the unit may not implement it); missing data restarts with the other
    acquisition-mode value.
    """

    params: StartupParams = field(default_factory=StartupParams)
    mode_value: tcm.AcquisitionMode = tcm.AcquisitionMode.CONTINUOUS
    state: StartupState = StartupState.CONFIGURING
    restarts: int = 0
    skipped_steps: int = 0
    _frames: tuple[tcm.TcmFrame, ...] = ()
    _step: int = 0
    _sent_at: float = 0.0
    _tries: int = 0
    _streaming_since: float = 0.0
    _got_data: bool = False
    _last_data: float = 0.0
    _mode_worked: bool = False

    def start(self, now: float) -> list[bytes]:
        acq = tcm.AcqParams(mode=self.mode_value, flush_filter=tcm.CONTINUOUS_20HZ.flush_filter,
                            acquire_delay_s=tcm.CONTINUOUS_20HZ.acquire_delay_s,
                            sample_delay_s=tcm.CONTINUOUS_20HZ.sample_delay_s)
        self._frames = tcm.configuration_frames(acq_params=acq)
        self._step = 0
        self._tries = 0
        self._got_data = False
        self.state = StartupState.CONFIGURING
        return self._send_current(now)

    def _send_current(self, now: float) -> list[bytes]:
        out: list[bytes] = []
        # Frames without a reply are sent back to back.
        while self._step < len(self._frames):
            frame = self._frames[self._step]
            out.append(tcm.encode_frame(frame))
            self._sent_at = now
            self._tries += 1
            if tcm.expected_reply(frame) is not None:
                return out
            self._step += 1
            self._tries = 0
        self.state = StartupState.STREAMING
        self._streaming_since = now
        return out

    def on_frame(self, frame: tcm.TcmFrame, now: float) -> list[bytes]:
        if isinstance(frame, tcm.DataResp):
            self._got_data = True
            self._mode_worked = True
            self._last_data = now
            return []
        if self.state is StartupState.CONFIGURING and self._step < len(self._frames):
            want = tcm.expected_reply(self._frames[self._step])
            if want is not None and isinstance(frame, want):
                self._step += 1
                self._tries = 0
                return self._send_current(now)
        return []

    def poll(self, now: float) -> list[bytes]:
        if self.state is StartupState.CONFIGURING:
            if now - self._sent_at < self.params.reply_timeout_s:
                return []
            if self._tries >= self.params.retries:
                self.skipped_steps += 1
                self._step += 1
                self._tries = 0
            return self._send_current(now)
        since = self._last_data if self._got_data else self._streaming_since
        if now - since > self.params.data_timeout_s:
            self.restarts += 1
            if not self._mode_worked:
                self.mode_value = (tcm.AcquisitionMode.POLLED if self.mode_value is tcm.AcquisitionMode.CONTINUOUS
                                   else tcm.AcquisitionMode.CONTINUOUS)
            return self.start(now)
        return []

    def data_seen(self) -> bool:
        return self._got_data
