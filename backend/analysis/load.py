"""Reading an export for the analysis: its trial-level tables, checked against what it needs.

An export is a folder or a zip file holding ``participants``, ``sessions``,
``trials``, ``survey_responses``, ``perception`` and ``codebook`` (see
``backend.export.csv``), each as ``<name>.parquet`` or ``<name>.csv``
(Parquet preferred when both are there; in a zip, the files may sit in one
sub-folder). Only the columns the analysis uses are read, and ``samples`` and
``events`` never are: the analysis needs trial-level data only, so it runs in
seconds on a study whose samples.csv is gigabytes.

Anything missing (a file, a column) or a codebook version this code does not
know raises ``AnalysisInputError`` naming it; nothing is written then.
"""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import pandas as pd

#: Codebook versions this analysis knows, with what changed in each.
KNOWN_CODEBOOK_VERSIONS: Final[dict[int, str]] = {
    1: (
        "the first versioned export: alpha changes counted as a person makes them, alpha_std "
        "exactly 0 when constant, the path until the grasp, alpha start/min/max/final"
    ),
}

#: The files the analysis reads, with the columns each must have (every codebook version).
REQUIRED_COLUMNS: Final[dict[str, tuple[str, ...]]] = {
    "participants": ("id", "code"),
    "sessions": ("id", "participant_id", "status", "participant_code"),
    "trials": (
        "id",
        "session_id",
        "phase",
        "step",
        "status",
        "attempt",
        "success_confirmed",
        "alpha_mode",
        "alpha_initial",
        "data_collection",
        "path_length_m",
        "alpha_mean",
        "alpha_std",
        "alpha_changes",
        "theta_d_mean_rad",
        "participant_code",
    ),
    "survey_responses": (
        "session_id",
        "round",
        "trial_id",
        "instrument",
        "item",
        "score",
        "participant_code",
    ),
    "perception": (
        "session_id",
        "participant_code",
        "round",
        "alpha_first",
        "alpha_second",
        "delta",
        "trial_first_id",
        "trial_second_id",
        "answer",
        "correct_answer",
        "correct",
    ),
    "codebook": ("file", "column", "codebook_version"),
}

#: Columns of later measures, read when present: a test that needs one that is absent
#: gives no result and names the column (``Export.missing``).
OPTIONAL_COLUMNS: Final[dict[str, tuple[str, ...]]] = {
    "trials": (
        "path_length_to_grasp_m",
        "alpha_start",
        "alpha_min",
        "alpha_max",
        "alpha_final",
        "alpha_perceptible_change",
        # The assistance that ran (beyond the paper): a condition of its own.
        "alpha_cap",
        "theta_max_rad",
    ),
}

#: Files of an export the analysis never opens (sample- and event-level data).
NOT_READ: Final = ("samples", "events")


class AnalysisInputError(ValueError):
    """The export cannot be analysed as it is; the message names what is wrong."""


@dataclass
class Export:
    """The trial-level tables of one export, as pandas DataFrames (only the columns used)."""

    source: str
    codebook_version: int
    tables: dict[str, pd.DataFrame]
    #: The format each table was read from: "csv" or "parquet".
    formats: dict[str, str] = field(default_factory=dict)

    def __getitem__(self, name: str) -> pd.DataFrame:
        return self.tables[name]

    def has(self, table: str, column: str) -> bool:
        """The export has ``column`` in ``table``."""
        return column in self.tables[table].columns

    def missing(self, table: str, column: str) -> str | None:
        """Why a test needing ``table.column`` cannot run, or None when it is there."""
        if self.has(table, column):
            return None
        return (
            f"{table}.csv has no column {column} (codebook version {self.codebook_version}: "
            "the export predates that measure; export the study again with a newer SoA Lab)"
        )


class _Source:
    """The files of an export folder or zip, by table name (``trials`` -> its file)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._zip: zipfile.ZipFile | None = None
        self._members: dict[str, str] = {}
        if path.is_dir():
            names = [p.name for p in path.iterdir() if p.is_file()]
            self._members = {n: n for n in names}
        elif path.is_file() and zipfile.is_zipfile(path):
            self._zip = zipfile.ZipFile(path)
            for info in self._zip.infolist():
                if info.is_dir():
                    continue
                base = info.filename.rsplit("/", 1)[-1]
                if base in self._members:
                    raise AnalysisInputError(
                        f"{path}: the zip holds {base} twice "
                        f"({self._members[base]} and {info.filename})"
                    )
                self._members[base] = info.filename
        elif path.exists():
            raise AnalysisInputError(f"{path} is neither an export folder nor a zip file")
        else:
            raise AnalysisInputError(f"{path}: no such export folder or zip file")

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()

    def find(self, table: str) -> tuple[str, str]:
        """(file name, format) of ``table``; ``AnalysisInputError`` when it is not there."""
        for fmt in ("parquet", "csv"):
            name = f"{table}.{fmt}"
            if name in self._members:
                return name, fmt
        raise AnalysisInputError(f"{self.path}: the export has no {table}.csv (or .parquet)")

    def _open(self, name: str) -> Any:
        if self._zip is not None:
            return io.BytesIO(self._zip.read(self._members[name]))
        return self.path / self._members[name]

    def columns(self, name: str, fmt: str) -> list[str]:
        """The header of file ``name``."""
        if fmt == "parquet":
            import pyarrow.parquet as pq  # type: ignore[import-untyped]  # noqa: PLC0415

            return list(pq.read_schema(self._open(name)).names)
        return list(pd.read_csv(self._open(name), nrows=0).columns)

    def read(self, name: str, fmt: str, columns: list[str]) -> pd.DataFrame:
        """Only ``columns`` of file ``name`` (CSV: an empty field is NULL)."""
        if fmt == "parquet":
            return pd.read_parquet(self._open(name), columns=columns)
        try:
            return pd.read_csv(self._open(name), usecols=columns, low_memory=False)
        except (ValueError, pd.errors.ParserError) as exc:
            raise AnalysisInputError(f"{name}: cannot be read as CSV: {exc}") from None


def _codebook_version(codebook: pd.DataFrame, name: str) -> int:
    versions = codebook["codebook_version"].dropna().unique()
    if len(versions) != 1:
        raise AnalysisInputError(
            f"{name}: codebook_version must be one value in every row, found "
            f"{sorted(map(str, versions)) or 'none'}"
        )
    try:
        version = int(str(versions[0]).strip())
    except ValueError:
        raise AnalysisInputError(
            f"{name}: codebook_version {versions[0]!r} is not a version number"
        ) from None
    if version not in KNOWN_CODEBOOK_VERSIONS:
        known = ", ".join(map(str, KNOWN_CODEBOOK_VERSIONS))
        raise AnalysisInputError(
            f"{name}: codebook version {version} is not one this analysis knows "
            f"(known: {known}); analyse it with the SoA Lab that wrote it, or a newer one"
        )
    return version


def load_export(path: str | os.PathLike[str]) -> Export:
    """The trial-level tables of the export at ``path`` (folder or zip), checked.

    ``AnalysisInputError`` names the first problem: no such export, a missing
    file or column, an unreadable file, an unknown codebook version.
    """
    source = _Source(Path(path))
    try:
        tables: dict[str, pd.DataFrame] = {}
        formats: dict[str, str] = {}
        # The codebook first: its version says what the other files hold.
        order = ["codebook", *(t for t in REQUIRED_COLUMNS if t != "codebook")]
        version = 0
        for table in order:
            name, fmt = source.find(table)
            header = source.columns(name, fmt)
            if table == "codebook" and "codebook_version" not in header:
                raise AnalysisInputError(
                    f"{name} has no codebook_version column: the export predates versioned "
                    "codebooks (its trial measures differ); export the study again"
                )
            for column in REQUIRED_COLUMNS[table]:
                if column not in header:
                    raise AnalysisInputError(f"{name} has no column {column}")
            wanted = [
                c
                for c in (*REQUIRED_COLUMNS[table], *OPTIONAL_COLUMNS.get(table, ()))
                if c in header
            ]
            tables[table] = source.read(name, fmt, wanted)[wanted]  # one order, any format
            formats[table] = fmt
            if table == "codebook":
                version = _codebook_version(tables[table], name)
        return Export(str(path), version, tables, formats)
    finally:
        source.close()
