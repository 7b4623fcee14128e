"""What the OS is asked for on the control loop's behalf, and how missed ticks are explained."""

from __future__ import annotations

import contextlib
import glob
import logging
import math
import os
import struct
import subprocess
import sys
import time

import pytest

from backend.control.loop import ControlLoop, RealTimeClock
from backend.control.realtime import (
    CPU_LATENCY_DEVICE,
    CpuWakeupLatency,
    hold_cpu_wakeup_latency,
)
from backend.inputs.state import LatestInput
from backend.storage.recorder import MemoryRecorder
from sim.tasks import goal_position


def _current_limit_us() -> int:
    with open(CPU_LATENCY_DEVICE, "rb") as f:
        return int(struct.unpack("=i", f.read(4))[0])


def test_the_latency_request_writes_an_int32_and_holds_until_the_context_closes(tmp_path):
    device = tmp_path / "latency"
    device.write_bytes(b"")
    request = CpuWakeupLatency(25, device=str(device))
    with request:
        assert request.active
        assert struct.unpack("=i", device.read_bytes()) == (25,)
    assert not request.active


def test_a_missing_latency_device_leaves_the_loop_running_and_says_why(tmp_path, caplog):
    with caplog.at_level(logging.WARNING), CpuWakeupLatency(0, device=str(tmp_path / "none")) as r:
        assert not r.active
    assert "could not request a CPU wake-up latency" in caplog.text


def test_bad_latency_limits_are_refused():
    with pytest.raises(ValueError, match="limit_us"):
        CpuWakeupLatency(-1)


def test_the_kernel_holds_the_request_only_while_it_is_open():
    if not os.access(CPU_LATENCY_DEVICE, os.W_OK):
        pytest.skip(f"{CPU_LATENCY_DEVICE} is not writable here (needs root)")
    with CpuWakeupLatency(7) as request:
        assert request.active
        fd = request._fd
        assert fd is not None
        assert _current_limit_us() <= 7
    with pytest.raises(OSError):
        os.fstat(fd)  # the request's file is closed, which is what releases it
    if not _holders():  # nobody else (no other process, no service in this one) holds one
        assert _current_limit_us() > 7


def test_a_request_is_held_once_and_minus_one_makes_none():
    with hold_cpu_wakeup_latency(-1) as none:
        assert none is None
    request = CpuWakeupLatency(0, device=os.devnull)
    with request, pytest.raises(RuntimeError, match="already held"):
        request.__enter__()
    assert not request.active


def _holders() -> bool:
    """Whether any process has the latency device open (its request stays)."""
    for fd_dir in glob.glob("/proc/[0-9]*/fd"):
        with contextlib.suppress(OSError):
            for fd in os.listdir(fd_dir):
                with contextlib.suppress(OSError):
                    if os.readlink(os.path.join(fd_dir, fd)) == CPU_LATENCY_DEVICE:
                        return True
    return False


def test_service_priority_is_inherited_by_later_threads_and_left_for_bulk_work():
    """Run in a fresh interpreter: the test process itself must keep its priority."""
    script = """
import os, threading
from backend.control.realtime import normal_priority, raise_service_priority
ok = raise_service_priority()
seen = {}
t = threading.Thread(target=lambda: seen.update(policy=os.sched_getscheduler(0),
                                               prio=os.sched_getparam(0).sched_priority))
t.start(); t.join()
with normal_priority():
    inside = os.sched_getscheduler(0)
restored = os.sched_getscheduler(0)
print(ok, seen["policy"] == os.SCHED_FIFO, seen["prio"],
      inside == os.SCHED_OTHER, restored == (os.SCHED_FIFO if ok else os.SCHED_OTHER))
"""
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=60
    )
    ok, fifo, prio, normal_inside, restored = out.stdout.split()
    assert (normal_inside, restored) == ("True", "True")  # bulk work runs normally, then back
    if ok == "False":  # no CAP_SYS_NICE: the service runs at normal priority
        assert fifo == "False"
        assert "could not give the service's threads real-time priority" in out.stderr
    else:
        assert (fifo, prio) == ("True", "1")


class _StallingClock(RealTimeClock):
    """Real time that stalls ``stall_s`` after reaching deadline index ``at``, by ``how``."""

    def __init__(self, period_s: float, at: int, stall_s: float, how: str) -> None:
        super().__init__()
        self.period_s, self.at, self.stall_s, self.how = period_s, at, stall_s, how
        #: The stall's own thread CPU time over its wall time (s/s), once it has run.
        self.stall_cpu_share = math.nan

    def sleep_until(self, deadline: float) -> None:
        super().sleep_until(deadline)
        if round(deadline / self.period_s) == self.at:
            wall0, cpu0 = time.perf_counter(), time.thread_time()
            if self.how == "sleep":  # off the CPU, as when the OS or the hypervisor holds it
                time.sleep(self.stall_s)
            else:  # on it, as in a long garbage collection
                end = time.thread_time() + self.stall_s
                while time.thread_time() < end:
                    pass
            wall, cpu = time.perf_counter() - wall0, time.thread_time() - cpu0
            self.stall_cpu_share = cpu / wall


@pytest.mark.parametrize("how", ["sleep", "spin"])
def test_a_missed_tick_says_whether_its_thread_was_waiting_or_busy(twin_robot, how):
    twin_robot.reset("cylinder", "near")
    # 20 ms: a busy stall is judged waiting only if the OS takes the CPU for about as long.
    clock = _StallingClock(0.002, at=20, stall_s=0.02, how=how)
    loop = ControlLoop(
        twin_robot, LatestInput(), MemoryRecorder(), goal_position("cylinder", "near"), clock=clock
    )
    stats = loop.run(duration_s=0.1)
    assert stats.missed_ticks >= 9
    assert stats.missed_ticks == stats.missed_ticks_busy + stats.missed_ticks_waiting
    if how == "sleep":
        assert stats.missed_ticks_waiting >= 9
    elif clock.stall_cpu_share >= 0.6:
        # The spin held the CPU: busy (the loop calls a thread that ran under half of the
        # time since its last tick waiting). On a loaded machine the OS can take the CPU
        # from the spinning thread for most of the stall, and then waiting is the answer;
        # near one half, the ticks around the stall decide, and either answer is right.
        assert stats.missed_ticks_busy >= 9, clock.stall_cpu_share
    elif clock.stall_cpu_share < 0.4:
        assert stats.missed_ticks_waiting >= 9, clock.stall_cpu_share
