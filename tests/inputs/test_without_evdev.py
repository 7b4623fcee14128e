"""Without python-evdev (macOS, Windows) the service starts; --input server says why not."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def test_the_service_imports_without_evdev_and_server_input_gives_one_clear_error():
    script = textwrap.dedent(
        """
        import sys
        sys.modules["evdev"] = None  # as if it were not installed: importing it fails
        import backend.main, backend.runtime, backend.cli
        assert "backend.inputs.server_devices" not in sys.modules
        from backend.runtime import ServerInputUnavailableError, check_server_input
        try:
            check_server_input()
        except ServerInputUnavailableError as exc:
            print(exc)
        code = backend.cli.main(["devices"])
        print("devices exit", code)
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True
    )
    assert "Linux only" in done.stdout and "--input page" in done.stdout
    assert "devices exit 2" in done.stdout
    assert "python-evdev" in done.stderr  # `soalab devices`: one line on stderr, exit 2
