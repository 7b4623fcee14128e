"""The control service on the Gen3 driver: a fault mid-trial interrupts it, with the reason."""

from __future__ import annotations

import pytest

from backend.control.loop import LoopConfig, RealTimeClock
from backend.control.service import ControlService, ServiceError, TrialSpec, wait_until
from backend.robots.gen3 import Gen3Config
from backend.robots.kortex_emulator.robot import EmulatedGen3
from backend.storage.store import DatabaseTrialStore


def test_a_fault_mid_trial_interrupts_it_and_blocks_the_next_until_cleared(tmp_path):
    store = DatabaseTrialStore.open(f"sqlite:///{tmp_path / 'soalab.db'}")
    robot = EmulatedGen3(Gen3Config(command_timeout_s=0.3, feedback_timeout_s=0.5))
    service = ControlService(
        robot, store, config=LoopConfig(rate_hz=robot.control_rate_hz), clock=RealTimeClock()
    )
    service.start()
    try:
        assert service.loop.config.rate_hz == 40.0
        trial_id = service.start_trial(TrialSpec("cylinder", "far"))
        robot.arm.inject_fault(bank_a=1 << 7)
        assert wait_until(lambda: service.current_trial_id is None, 5.0)
        assert "fault" in (service.snapshot()["robot_fault"] or "")
        with pytest.raises(ServiceError, match="fault"):
            service.start_trial(TrialSpec("cylinder", "far"))
        assert service.clear_robot_faults() is not None
        assert wait_until(lambda: robot.fault is None, 5.0)
        next_id = service.start_trial(TrialSpec("cylinder", "far"))
        service.stop_trial()
    finally:
        service.shutdown()
        store.flush()
    trial = store.get_trial(trial_id)
    assert trial is not None and trial["status"] == "interrupted"
    events = store.list_events(trial_id)
    faults = [e for e in events if e["kind"] == "robot_fault"]
    assert len(faults) == 1 and "ARMSTATE_IN_FAULT" in faults[0]["detail"]["reason"]
    cleared = [e for e in store.list_events() if e["kind"] == "robot_faults_cleared"]
    assert len(cleared) == 1 and cleared[0]["trial_id"] is None
    assert store.get_trial(next_id)["status"] == "aborted"
    store.close()
