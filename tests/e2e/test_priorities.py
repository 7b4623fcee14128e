"""A served service's scheduling: the control thread first, then the service and its 3D view.

The control loop runs in a process of its own (``backend.control.process``): its control
thread outranks every other thread of the service's processes.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from backend.control.realtime import CONTROL_THREAD_RT_PRIORITY, SERVICE_RT_PRIORITY


def _threads(pid: int) -> dict[int, tuple[str, int, int]]:
    """Each thread of ``pid``: (name, policy, priority)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        tid = int(task.name)
        name = (task / "comm").read_text().strip()
        out[tid] = (name, os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
    return out


def _real_time_allowed() -> bool:
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    done = subprocess.run([sys.executable, "-c", probe], check=False, capture_output=True)
    return done.returncode == 0


def _threads_before_serving() -> int:
    """Threads a fresh ``soalab`` process has before it serves (numpy's BLAS pool)."""
    probe = "import os, backend.cli; print(len(os.listdir('/proc/self/task')) - 1)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return int(out.stdout)


def test_the_control_thread_outranks_the_service_and_its_view(server):
    with server.api() as api:
        view_pid = api.get("/api/loop-stats").json()["view"]["pid"]
        control_pid = api.get("/api/state").json()["control_process"]["pid"]
    assert control_pid not in (None, server.proc.pid)
    service = _threads(server.proc.pid)
    control = _threads(control_pid)
    in_service = [t[1:] for t in service.values()]
    in_control = [t[1:] for t in control.values()]
    if _real_time_allowed():
        # The control loop's process: the control thread first, every other thread it
        # started (the pipe's receiver and sender, the trial supervisor) with the service;
        # only native threads started before (numpy's BLAS pool, never holding the GIL)
        # stay normal.
        assert in_control.count((os.SCHED_FIFO, CONTROL_THREAD_RT_PRIORITY)) == 1, control
        normal = [p for p in in_control if p[0] == os.SCHED_OTHER]
        assert len(normal) <= _threads_before_serving(), control
        assert in_control.count((os.SCHED_FIFO, SERVICE_RT_PRIORITY)) >= 2, control
        assert len(normal) + in_control.count((os.SCHED_FIFO, SERVICE_RT_PRIORITY)) + 1 == len(
            in_control
        )
        # The web server's process has no control thread: the web server, the writer and
        # the control process's pipe run at the service's priority.
        assert (os.SCHED_FIFO, CONTROL_THREAD_RT_PRIORITY) not in in_service, service
        assert in_service.count((os.SCHED_FIFO, SERVICE_RT_PRIORITY)) >= 3, service
        normal = [p for p in in_service if p[0] == os.SCHED_OTHER]
        assert len(normal) <= _threads_before_serving(), service
        assert len(normal) + in_service.count((os.SCHED_FIFO, SERVICE_RT_PRIORITY)) == len(
            in_service
        )
    else:  # no CAP_SYS_NICE: all at normal priority, and the log says so
        assert {p[0] for p in in_service + in_control} == {os.SCHED_OTHER}
        assert "could not give the service's threads real-time priority" in server.log()
    # The 3D view ranks with the service: its frames wait for no ordinary process.
    view = {t[1:] for t in _threads(view_pid).values()}
    if _real_time_allowed():
        assert view == {(os.SCHED_FIFO, SERVICE_RT_PRIORITY)}, view
    else:
        assert {p[0] for p in view} == {os.SCHED_OTHER}
