"""Emulated PNI TCM5 compass: answers the configuration frames and streams
kDataResp in continuous mode, with the paper's accuracy figures as noise.

Spec (docs/paper-orchard-navigation.md): heading 0.3 deg RMS, pitch 0.2, roll 0.5,
resolution 0.1 deg, output 20 Hz. Pure: bytes in, bytes out, time passed in; the
seeded ``numpy.random.Generator`` makes runs reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rowpilot.protocol import compass_tcm as tcm


@dataclass(frozen=True)
class TcmEmulatorParams:
    heading_noise_deg: float = 0.3  # RMS, spec
    pitch_noise_deg: float = 0.2
    roll_noise_deg: float = 0.5
    resolution_deg: float = 0.1
    # The device reports magnetic heading: magnetic = true - declination (east +).
    declination_deg: float = 0.0
    temperature_c: float = 25.0
    module_type: str = "TCM5"
    revision: str = "1208"


def _quantise(value: float, step: float) -> float:
    return round(value / step) * step if step > 0 else value


class TcmEmulator:
    def __init__(self, params: TcmEmulatorParams, rng: np.random.Generator) -> None:
        self.params = params
        self._rng = rng
        self._framer = tcm.TcmFramer()
        self.components: tuple[tcm.ComponentId, ...] = tcm.DEFAULT_COMPONENTS
        self.acq = tcm.AcqParams(mode=tcm.AcquisitionMode.POLLED, flush_filter=False, acquire_delay_s=0.0,
                                 sample_delay_s=0.05)
        self.streaming = False
        self._next_sample = 0.0
        self.frames_in = 0

    @property
    def period_s(self) -> float:
        return max(self.acq.sample_delay_s, 0.01)

    def receive(self, data: bytes, now: float, attitude: tuple[float, float, float]) -> bytes:
        """Bytes from the host; returns the device's replies."""
        out = b""
        for frame in self._framer.feed(data):
            self.frames_in += 1
            out += self._answer(frame, now, attitude)
        return out

    def _answer(self, frame: tcm.TcmFrame, now: float, attitude: tuple[float, float, float]) -> bytes:
        if isinstance(frame, tcm.GetModInfo):
            return tcm.encode_frame(tcm.ModInfoResp(self.params.module_type, self.params.revision))
        if isinstance(frame, tcm.SetConfig):
            return tcm.encode_frame(tcm.SetConfigDone())
        if isinstance(frame, tcm.SetDataComponents):
            self.components = frame.components
            return b""
        if isinstance(frame, tcm.SetAcqParams):
            self.acq = frame.params
            return tcm.encode_frame(tcm.SetAcqParamsDone())
        if isinstance(frame, tcm.GetAcqParams):
            return tcm.encode_frame(tcm.GetAcqParamsResp(self.acq))
        if isinstance(frame, tcm.StartContinuousMode):
            # The TCM manual's reading: mode 1 = continuous (docs/compass-tcm.md).
            self.streaming = self.acq.mode is tcm.AcquisitionMode.CONTINUOUS
            self._next_sample = now + self.period_s
            return b""
        if isinstance(frame, tcm.StopContinuousMode):
            self.streaming = False
            return b""
        if isinstance(frame, tcm.GetData):
            return self.data_frame(*attitude)
        return b""

    def data_frame(self, heading_deg: float, pitch_deg: float, roll_deg: float) -> bytes:
        """One kDataResp for the given true attitude (noise and quantisation added)."""
        p = self.params
        rng = self._rng
        heading = _quantise(heading_deg - p.declination_deg + rng.normal(0.0, p.heading_noise_deg),
                            p.resolution_deg) % 360.0
        pitch = min(max(_quantise(pitch_deg + rng.normal(0.0, p.pitch_noise_deg), p.resolution_deg), -90.0), 90.0)
        roll = min(max(_quantise(roll_deg + rng.normal(0.0, p.roll_noise_deg), p.resolution_deg), -180.0), 180.0)
        data = tcm.CompassData(heading_deg=heading, pitch_deg=pitch, roll_deg=roll,
                               temperature_c=p.temperature_c, distortion=False, calibrated=True)
        return tcm.encode_frame(tcm.DataResp.from_compass_data(data, self.components))

    def poll(self, now: float, attitude: tuple[float, float, float]) -> bytes:
        """Continuous-mode output due by ``now`` (at most one frame per call)."""
        if not self.streaming or now < self._next_sample:
            return b""
        self._next_sample += self.period_s
        if self._next_sample < now:  # fell behind (paused process): do not burst
            self._next_sample = now + self.period_s
        return self.data_frame(*attitude)
