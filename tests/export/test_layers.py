"""The export sits above storage and study: storage never imports either of them."""

from __future__ import annotations

import subprocess
import sys


def test_storage_imports_neither_the_study_nor_the_export() -> None:
    # A fresh interpreter: what importing every storage module pulls in, and nothing else.
    code = (
        "import pkgutil, importlib, sys, backend.storage as s\n"
        "for m in pkgutil.iter_modules(s.__path__):\n"
        "    importlib.import_module('backend.storage.' + m.name)\n"
        "up = ('backend.study', 'backend.export')\n"
        "bad = sorted(n for n in sys.modules if n.startswith(up))\n"
        "print(' '.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert out == "", f"backend.storage imports {out}"
