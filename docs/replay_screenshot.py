"""The README's picture of the replay page: two recorded trials side by side, in headless Chromium.

    uv run python docs/replay_screenshot.py --data-dir ./data --trial 1 --trial 2 \
        --out docs/img/replay-pair.png

The page is scrubbed to 55 % of the shorter trial, then photographed after
``--settle`` seconds (software WebGL on a loaded host needs minutes).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

from backend.bench_server import CHROMIUM_ARGS, chromium_path
from backend.config import Settings
from backend.replay.recording import load_from_database
from backend.replay.view import ReplayView


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", type=Path, required=True)
    parser.add_argument("--trial", type=int, action="append", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--settle", type=float, default=200.0, help="seconds before the picture")
    args = parser.parse_args()
    url = Settings(data_dir=args.data_dir).resolved_database_url
    recordings = [load_from_database(url, n) for n in args.trial]
    with ReplayView(recordings, port=0) as view, sync_playwright() as p:
        view.seek(0.55 * min(r.duration_s for r in recordings))
        browser = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        page.goto(view.url, wait_until="domcontentloaded", timeout=600_000)
        time.sleep(args.settle)
        page.screenshot(path=str(args.out), timeout=600_000)
        browser.close()
    print(f"{args.out}")


if __name__ == "__main__":
    main()
