"""Named points where a test may have the service killed (``SIGKILL``, nothing flushed).

``SOALAB_CRASH_AT=<name>`` in a server's environment kills it the first time it
reaches ``crash_point(<name>)``; unset (always, outside the crash tests) the call
only reads the environment. The points sit inside windows whose outcome after a
crash matters, e.g. between a trial's row and its session's transition.
"""

from __future__ import annotations

import os
import signal

CRASH_AT_ENV = "SOALAB_CRASH_AT"

#: Inside the start's transaction: the trial's row and its session's transition written,
#: not committed.
START_TRIAL_UNCOMMITTED = "start_trial:uncommitted"
#: Just after the start's transaction committed, before the loop starts the trial.
START_TRIAL_COMMITTED = "start_trial:committed"

CRASH_POINTS = (START_TRIAL_UNCOMMITTED, START_TRIAL_COMMITTED)


def crash_point(name: str) -> None:
    """SIGKILL this process if ``$SOALAB_CRASH_AT`` names this point."""
    if name not in CRASH_POINTS:
        raise ValueError(f"unknown crash point {name!r}; known: {CRASH_POINTS}")
    if os.environ.get(CRASH_AT_ENV) == name:
        os.kill(os.getpid(), signal.SIGKILL)
