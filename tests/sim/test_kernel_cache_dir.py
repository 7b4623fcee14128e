"""Where the compiled IK kernels are cached: numba's own places, else a temporary folder.

Root ignores file permissions, so an unwritable place is stood in for by ``os.access``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from sim import cartesian


def test_numba_s_own_places_are_used_when_the_module_folder_is_writable() -> None:
    assert cartesian._numba_cache_dir() is None or os.environ.get("NUMBA_CACHE_DIR")


def test_a_cache_dir_set_by_the_deployment_is_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/srv/numba")
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    assert cartesian._numba_cache_dir() is None


def test_nothing_writable_falls_back_to_the_temporary_directory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    monkeypatch.setattr("tempfile.gettempdir", lambda: str(tmp_path))
    got = cartesian._numba_cache_dir()
    assert got is not None and Path(got).parent == tmp_path


def test_a_writable_home_cache_is_enough(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    module_dir = Path(cartesian.__file__).resolve().parent
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "not-yet" / "cache"))
    monkeypatch.setattr(
        os, "access", lambda path, mode: not str(Path(path).resolve()).startswith(str(module_dir))
    )
    assert cartesian._numba_cache_dir() is None
