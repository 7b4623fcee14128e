"""Child process of the crash test: writes samples through a SampleWriter until killed.

Usage: python crash_child.py DATABASE_URL TRIAL_ID RATE_HZ

After every 10th sample it prints "<samples enqueued so far> <time.monotonic()>"
and flushes stdout, so the parent knows what had been enqueued when.
"""

from __future__ import annotations

import sys
import time

from backend.storage.db import make_engine
from backend.storage.writer import SampleWriter
from tests.storage._helpers import make_sample


def main() -> None:
    url, trial_id, rate_hz = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    engine = make_engine(url)
    writer = SampleWriter(engine, interval_s=0.02)
    rec = writer.recorder_for(trial_id)
    period = 1.0 / rate_hz
    start = time.monotonic()
    i = 0
    while True:
        rec.append(make_sample(i))
        i += 1
        if i % 10 == 0:
            print(i, time.monotonic(), flush=True)
        delay = start + i * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)


if __name__ == "__main__":
    main()
