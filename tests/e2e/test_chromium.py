"""Finding a Chromium: PATH first, then Playwright's own, then one clear message."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from backend.chromium import ChromiumMissingError, ensure_chromium, find_chromium


def _executable(path: Path, text: str) -> Path:
    path.write_text(text)
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def test_a_chromium_on_path_is_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    chrome = _executable(tmp_path / "google-chrome", "#!/bin/sh\nexit 0\n")
    monkeypatch.setenv("PATH", str(tmp_path))
    assert find_chromium() == str(chrome)


def test_no_chromium_and_a_failed_install_give_one_message_with_the_fix(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # An interpreter whose Playwright has no browser and cannot download one.
    log = tmp_path / "calls"
    python = _executable(
        tmp_path / "python",
        f'#!/bin/sh\necho "$*" >> {log}\necho "Error: Download failure, code=1" >&2\nexit 1\n',
    )
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(ChromiumMissingError) as err:
        ensure_chromium(python=str(python))
    message = str(err.value)
    assert "apt-get install -y chromium" in message
    assert "Download failure" in message
    assert "-m playwright install chromium" in log.read_text()  # the install was tried
    assert os.linesep not in message  # one line
