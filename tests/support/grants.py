"""A test playing the supervisor towards a real bridge: signed grants that answer
the bridge's latest challenge (protocol/grant.py), with the vehicle's key file."""

from __future__ import annotations

from pathlib import Path

from rowpilot.protocol import messages as m
from rowpilot.protocol.grant import CommandSigner, GrantSigner, StandInSupervisor
from rowpilot.services.runtime.clock import monotonic
from rowpilot.services.runtime.grant_key import load_or_create_grant_key


class TestGrants:
    """:class:`StandInSupervisor` with the key from ``key_file`` and this process's clock."""

    __test__ = False  # not a pytest class

    def __init__(self, key_file: Path, vehicle: str) -> None:
        self.key_file = key_file
        self.stand_in = StandInSupervisor(GrantSigner(load_or_create_grant_key(key_file), vehicle))

    @property
    def nonce(self) -> int | None:
        return self.stand_in.nonce

    def saw_payload(self, payload: bytes) -> None:
        try:
            self.stand_in.saw(m.decode(payload, m.SteerStatus))
        except Exception:  # noqa: BLE001 - a test reading its own bridge's output
            pass

    def auto(self, seq: int, ttl_s: float = 0.2) -> m.SupervisorMode:
        return self.stand_in.auto(seq, monotonic(), ttl_s)

    def manual(self, seq: int) -> m.SupervisorMode:
        return self.stand_in.manual(seq, monotonic())

    def command(self, cmd: m.SteerCommand) -> m.SteerCommand:
        """``cmd`` as the steering service sends it: on the latest challenge, signed."""
        signer = CommandSigner(self.stand_in.signer)
        signer.nonce = self.stand_in.nonce
        return signer.sign(cmd)
