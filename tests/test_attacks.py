"""The hostile network against the whole wheeled vehicle (real processes, the
embedded default: a router without access control, so any peer may publish
anything). Only the real supervisor's signed grants put an auto frame on the bus."""

from __future__ import annotations

import os

import pytest
import pytest_asyncio

from rowpilot.bench import attack
from rowpilot.bench.safety import RigSettings, VehicleRig

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(300)]

DURATION_S = 1.5


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def rig(tmp_path_factory):
    vehicle_rig = VehicleRig(RigSettings(vehicle=f"attack{os.getpid()}"), tmp_path_factory.mktemp("attack"))
    try:
        await vehicle_rig.start()
        yield vehicle_rig
    finally:
        await vehicle_rig.close()


async def test_forged_manual_then_auto_grants_put_no_auto_frame_on_the_bus(rig):
    res = await attack.forged_grants(rig, DURATION_S)
    assert res["rogue_messages"] > 500  # 200 Hz of forged grants and auto commands
    assert res["auto_frames_unexpected"] == 0, res
    assert res["processes_lost"] == 0, rig.dead()


async def test_forged_sequence_changes_nothing_while_the_supervisor_is_in_auto(rig):
    res = await attack.forged_in_auto(rig, DURATION_S)
    assert res["manual_frames_in_auto"] == 0, res
    assert res["auto_frames_during"] >= 0.8 * DURATION_S * 50, res  # the genuine engagement went on
    assert res["supervisor_still_in_the_same_engagement"], res
    assert res["processes_lost"] == 0, rig.dead()


async def test_replayed_grants_do_not_steer(rig):
    res = await attack.replayed_grants(rig, DURATION_S)
    assert res["recorded_grants"] >= 20 and res["replayed"] >= 20, res
    assert res["auto_frames_unexpected"] == 0, res
