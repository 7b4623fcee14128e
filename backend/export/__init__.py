"""The study's export: the codebook, the queries and one writer per format.

Above ``backend.storage`` (it reads the database) and ``backend.study`` (it asks
the study which trial was accepted and which answer is right).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Final

from sqlalchemy import Engine

from backend.export.csv import export_study
from backend.storage.store import DatabaseTrialStore

#: The formats ``export_store`` writes.
EXPORT_FORMATS: Final = ("csv", "parquet")


def export_store(
    store: DatabaseTrialStore,
    out_dir: str | os.PathLike[str],
    progress: Callable[[str], None] | None = None,
    *,
    files: Collection[str] | None = None,
    fmt: str = "csv",
) -> dict[str, int]:
    """Write every table of the study as CSV (or Parquet) with its codebook; rows per file.

    Flushes the store's writer first, so everything recorded so far is exported.
    ``files`` writes only those files (see ``backend.export.csv.export_study``).
    """
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"export format must be one of {EXPORT_FORMATS}, got {fmt!r}")
    store.flush()
    return export_engine(store.engine, out_dir, progress, files=files, fmt=fmt)


def export_engine(
    engine: Engine,
    out_dir: str | os.PathLike[str],
    progress: Callable[[str], None] | None = None,
    *,
    files: Collection[str] | None = None,
    fmt: str = "csv",
) -> dict[str, int]:
    """``export_store`` of the database behind ``engine`` (nothing to flush); rows per file."""
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"export format must be one of {EXPORT_FORMATS}, got {fmt!r}")
    if fmt == "parquet":
        from backend.export.parquet import export_study_parquet  # noqa: PLC0415

        return export_study_parquet(engine, Path(out_dir), progress=progress, files=files).rows
    return export_study(engine, Path(out_dir), progress=progress, files=files).rows
