"""Reading an export: folder, zip, Parquet; and bad input, refused with one clear error."""

from __future__ import annotations

import json
import zipfile

import pandas as pd
import pytest

from backend.analysis.load import AnalysisInputError, load_export
from backend.analysis.run import analyze_export
from backend.cli import main
from tests.analysis._handmade import write_export


@pytest.mark.parametrize(
    ("drop", "version", "message"),
    [
        ("perception", 1, "the export has no perception.csv (or .parquet)"),
        ("trials.alpha_std", 1, "trials.csv has no column alpha_std"),
        ("survey_responses.score", 1, "survey_responses.csv has no column score"),
        ("codebook.codebook_version", 1, "codebook.csv has no codebook_version column"),
        ("", 99, "codebook version 99 is not one this analysis knows (known: 1)"),
        ("", "two", "codebook_version 'two' is not a version number"),
    ],
)
def test_bad_exports_get_one_clear_error_and_nothing_is_written(
    tmp_path, capsys, drop, version, message
):
    export = write_export(tmp_path / "export", drop=drop, version=version)
    out = tmp_path / "report"
    with pytest.raises(AnalysisInputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        analyze_export(export, out)
    assert not out.exists()
    # The command: exit code 2, one line on stderr naming it, no traceback.
    assert main(["analyze", "--export", str(export), "--out", str(out)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("soalab: error: "), captured.err
    assert message in lines[0]
    assert "Traceback" not in captured.err and not out.exists()


def test_no_such_export(tmp_path, capsys):
    assert main(["analyze", "--export", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 2
    assert "no such export folder or zip file" in capsys.readouterr().err
    not_zip = tmp_path / "export.txt"
    not_zip.write_text("hello")
    with pytest.raises(AnalysisInputError, match="neither an export folder nor a zip file"):
        load_export(not_zip)


def _tables(export) -> dict[str, pd.DataFrame]:
    data = load_export(export)
    assert data.codebook_version == 1
    return data.tables


def test_a_zip_and_parquet_read_the_same_tables_as_the_folder(tmp_path):
    folder = write_export(tmp_path / "export")
    want = _tables(folder)
    archive = tmp_path / "export.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for path in folder.iterdir():
            zf.write(path, f"soalab-export/{path.name}")  # in a sub-folder, as unzipped ones are
    got = _tables(archive)
    for name, table in want.items():
        pd.testing.assert_frame_equal(got[name], table, obj=name)
    for name in ("trials", "survey_responses"):
        pd.read_csv(folder / f"{name}.csv").to_parquet(folder / f"{name}.parquet")
        (folder / f"{name}.csv").unlink()
    data = load_export(folder)
    assert data.formats["trials"] == data.formats["survey_responses"] == "parquet"
    for name, table in want.items():
        pd.testing.assert_frame_equal(data.tables[name], table, obj=name)


def test_the_command_prints_results_json_as_the_last_line(tmp_path, capsys):
    export = write_export(tmp_path / "export")
    out = tmp_path / "report"
    assert main(["analyze", "--export", str(export), "--out", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    last = json.loads(captured.out.strip().splitlines()[-1])
    assert last == json.loads((out / "results.json").read_text(encoding="utf-8"))
    assert set(last) >= {"participants", "rq1", "rq2", "rq3", "rq4", "rq5", "rq6"}
    stages = [line for line in captured.err.splitlines() if line.startswith("analyze: ")]
    assert len(stages) >= 5  # a progress line per stage, on stderr


def test_the_command_needs_an_export_or_a_data_dir(tmp_path, capsys):
    assert main(["analyze"]) == 2
    assert "give either --export" in capsys.readouterr().err
