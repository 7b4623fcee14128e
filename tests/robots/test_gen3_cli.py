"""`soalab serve --robot gen3` without Kinova's package: one line, exit 2, nothing started."""

from __future__ import annotations

import os
import subprocess
import sys


def test_serve_gen3_without_kortex_api_says_how_to_install_it(tmp_path):
    # A kortex_api that cannot be imported shadows an installed one (on a lab machine).
    hidden = tmp_path / "hide" / "kortex_api"
    hidden.mkdir(parents=True)
    (hidden / "__init__.py").write_text("raise ImportError('hidden by the test')\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "hide")}
    data = tmp_path / "data"
    proc = subprocess.run(
        [sys.executable, "-m", "backend.cli", "serve", "--robot", "gen3", "--data-dir", str(data)],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "kortex_api" in lines[0] and "--no-deps" in lines[0]
    assert "Running on the Gen3" in lines[0]
    assert not data.exists()  # nothing started
