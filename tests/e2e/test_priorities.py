"""A served process's scheduling: the control thread first, then the service and its 3D view."""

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
    threads = _threads(server.proc.pid)
    policies = [t[1:] for t in threads.values()]
    if _real_time_allowed():
        assert policies.count((os.SCHED_FIFO, CONTROL_THREAD_RT_PRIORITY)) == 1, threads
        # The web server, the writer, the trial supervisor at least; only native threads
        # started before serving (numpy's BLAS pool, which never holds the GIL) stay normal.
        assert policies.count((os.SCHED_FIFO, SERVICE_RT_PRIORITY)) >= 3, threads
        normal = [p for p in policies if p[0] == os.SCHED_OTHER]
        assert len(normal) <= _threads_before_serving(), threads
        assert len(normal) + policies.count((os.SCHED_FIFO, SERVICE_RT_PRIORITY)) + 1 == len(
            policies
        )
    else:  # no CAP_SYS_NICE: all at normal priority, and the log says so
        assert {p[0] for p in policies} == {os.SCHED_OTHER}
        assert "could not give the service's threads real-time priority" in server.log()
    # The 3D view ranks with the service: its frames wait for no ordinary process.
    view = {t[1:] for t in _threads(view_pid).values()}
    if _real_time_allowed():
        assert view == {(os.SCHED_FIFO, SERVICE_RT_PRIORITY)}, view
    else:
        assert {p[0] for p in view} == {os.SCHED_OTHER}
