"""What the operating system can do for the control thread: priority and wake-up latency.

Three requests, the usual set-up of a Linux control computer, all optional
(without root or ``CAP_SYS_NICE`` the service runs as before and the log says
so):

- ``raise_thread_priority``: the control thread runs under ``SCHED_FIFO``
  (priority 50), so no ordinary process on the machine can delay its ticks.
- ``raise_service_priority``: every other thread of the service runs under
  ``SCHED_FIFO`` at priority 1, the lowest real-time one. The control thread
  shares Python's GIL with the web server and the writer; when the OS parks a
  thread that holds the GIL to run an ordinary process (the browser showing
  the panel, say), the control thread waits for it: a priority inversion.
  At priority 1 these threads still yield to the control thread, but no
  ordinary process can park them. With the panel and the 3D view open in
  Chromium on two cores, this took missed ticks from about 1.4 % to 0.1 %
  (README, "Timing"). The 3D view's process inherits it too: its frames then
  wait for no ordinary process either (frame p95 7.9 -> 2.3 ms under the
  browser's load), and it still yields to the control thread.
- ``CpuWakeupLatency``: a PM QoS request (``/dev/cpu_dma_latency``) that keeps
  idle cores out of sleep states slower to leave than the limit. At 0 µs an
  idle core polls instead of halting. On a virtual machine a halted vCPU is
  handed back to the host, and a loop that sleeps between ticks then runs each
  tick from cold caches: here the tick cost falls by half (see README,
  "Timing"). The request holds while the file stays open.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import threading
from collections.abc import Iterator
from types import TracebackType

log = logging.getLogger(__name__)

#: SCHED_FIFO priority of the control thread where the OS allows it (1-99; 50 is the usual
#: middle ground for a control loop, below the kernel's own interrupt threads).
CONTROL_THREAD_RT_PRIORITY = 50

#: SCHED_FIFO priority of the service's other threads: the lowest real-time one, above
#: every ordinary process and below the control thread.
SERVICE_RT_PRIORITY = 1

#: Linux's PM QoS interface for the CPU wake-up latency limit (an int32 in µs).
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


def _set_fifo(tid: int, priority: int, what: str, consequence: str) -> bool:
    """Put thread ``tid`` (0: the caller) under SCHED_FIFO ``priority``; False if refused."""
    if not hasattr(os, "sched_setscheduler"):
        log.info("no real-time scheduling on this OS; %s keep(s) its priority", what)
        return False
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.warning(
            "could not give %s real-time priority %d (%s); it keeps the priority it had, "
            "so %s (see README, 'Timing')",
            what,
            priority,
            exc,
            consequence,
        )
        return False
    log.info("%s run(s) under SCHED_FIFO priority %d", what, priority)
    return True


def raise_thread_priority() -> bool:
    """Run the calling thread under SCHED_FIFO 50, so a busy machine cannot make it miss ticks.

    Needs root or CAP_SYS_NICE; without them the loop runs as before and says so.
    Linux's real-time throttling (95 % by default) keeps a runaway loop from locking the
    machine. Returns whether the OS allowed it.
    """
    return _set_fifo(
        threading.get_native_id(),
        CONTROL_THREAD_RT_PRIORITY,
        "the control thread",
        "a busy machine may make it miss ticks",
    )


def raise_service_priority() -> bool:
    """Run the calling thread, and every thread it starts from now on, at SCHED_FIFO 1.

    Call it first thing in the service's main thread: threads inherit their
    creator's policy, so the web server's, the writer's and the supervisor's
    threads all get it (threads that already exist, such as numpy's BLAS
    pool, keep theirs). Bulk work that holds a core for seconds runs under
    ``normal_priority``. Returns whether the OS allowed it.
    """
    return _set_fifo(
        0,
        SERVICE_RT_PRIORITY,
        "the service's threads",
        "a busy machine may hold the control loop up through the threads it shares the GIL with",
    )


@contextlib.contextmanager
def normal_priority() -> Iterator[None]:
    """Run the calling thread under the normal scheduler inside the block, then restore it.

    For bulk work on a service thread (an export that takes a core for a
    minute): at real-time priority it would outrank the 3D view and the
    browser, and count against the real-time budget that Linux's throttling
    shares with the control thread.
    """
    if not hasattr(os, "sched_getscheduler"):
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    if policy == os.SCHED_OTHER:
        yield
        return
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, param)


def hold_cpu_wakeup_latency(
    limit_us: int,
) -> contextlib.AbstractContextManager[CpuWakeupLatency | None]:
    """``CpuWakeupLatency(limit_us)``, or no request at all when ``limit_us`` is -1."""
    if limit_us < 0:
        return contextlib.nullcontext()
    return CpuWakeupLatency(limit_us)


class CpuWakeupLatency:
    """Hold a CPU wake-up latency limit of ``limit_us`` while the context is open.

    ``with CpuWakeupLatency(0):`` keeps every core out of halting sleep states
    for the duration; leaving the context (or the process ending) releases the
    request. ``active`` says whether the OS took it; when it could not (no such
    device, no permission) the loop runs all the same and the log says why.
    """

    def __init__(self, limit_us: int = 0, *, device: str = CPU_LATENCY_DEVICE) -> None:
        if not 0 <= limit_us <= 2_000_000_000:
            raise ValueError(f"limit_us must be within 0 .. 2e9 µs, got {limit_us}")
        self.limit_us = limit_us
        self.device = device
        self._fd: int | None = None

    @property
    def active(self) -> bool:
        """Whether the request is held now."""
        return self._fd is not None

    def __enter__(self) -> CpuWakeupLatency:
        if self._fd is not None:
            raise RuntimeError("this CPU wake-up latency request is already held")
        try:
            fd = os.open(self.device, os.O_WRONLY)
        except OSError as exc:
            log.warning(
                "could not request a CPU wake-up latency of %d µs (%s); ticks may run slower "
                "after each sleep (see README, 'Timing')",
                self.limit_us,
                exc,
            )
            return self
        try:
            os.write(fd, struct.pack("=i", self.limit_us))
        except OSError as exc:
            os.close(fd)
            log.warning("the CPU wake-up latency request was refused (%s)", exc)
            return self
        self._fd = fd
        log.info("holding a CPU wake-up latency limit of %d µs", self.limit_us)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
