"""The Parquet export holds what the CSV export holds, typed, in row groups, compressed."""

from __future__ import annotations

import csv

import pyarrow.parquet as pq
import pytest

from backend.export.codebook import FILE_COLUMNS
from backend.export.csv import format_value
from backend.export.parquet import arrow_schema, export_study_parquet, parquet_name
from tests.storage.test_export_study import build_study, exported  # noqa: F401 - a fixture


@pytest.mark.parametrize("row_group_rows", [3, 65_536])
def test_every_parquet_file_has_the_csv_files_rows_and_columns(
    exported,  # noqa: F811
    engine,
    tmp_path,
    row_group_rows,
):
    _, csv_result, csv_dir = exported
    out = tmp_path / "parquet"
    result = export_study_parquet(
        engine, out, block_rows=row_group_rows, row_group_rows=row_group_rows
    )
    assert sorted(p.name for p in out.iterdir()) == sorted(map(parquet_name, FILE_COLUMNS))
    for name in FILE_COLUMNS:
        f = pq.ParquetFile(out / parquet_name(name))
        assert f.schema_arrow == arrow_schema(name)
        assert f.metadata.num_rows == csv_result.rows[name] == result.rows[parquet_name(name)]
        if f.metadata.num_rows > row_group_rows:
            assert f.metadata.num_row_groups > 1  # streamed, not one table in memory
        for g in range(f.metadata.num_row_groups):
            assert f.metadata.row_group(g).column(0).compression == "ZSTD"
        with (csv_dir / name).open(newline="", encoding="utf-8") as fh:
            csv_rows = list(csv.reader(fh))
        assert csv_rows[0] == list(FILE_COLUMNS[name])
        floats = [i for i, fld in enumerate(f.schema_arrow) if fld.type == "double"]
        got = [[format_value(v) for v in row.values()] for row in f.read().to_pylist()]
        for row in (*got, *csv_rows[1:]):  # the CSV may write 0.0 as 0: compare the doubles
            for i in floats:
                row[i] = float(row[i]) if row[i] else None
        assert got == csv_rows[1:], name
