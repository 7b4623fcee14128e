"""The service's export, in a process of its own.

The samples of a SQLite database are read with ADBC's SQLite driver, which carries
its own copy of the SQLite library (3.53 today, beside the system's, which Python's
``sqlite3`` uses). Two copies of SQLite in one process break SQLite's locking: the
POSIX advisory locks belong to the process, so closing the database in one copy
drops the locks the other copy holds ("Multiple copies of SQLite linked into the
same application", section 2.2.1 of https://www.sqlite.org/howtocorrupt.html). The
service's writer keeps the database open through ``sqlite3`` all the time, so an
export read in the service's own process may let a connection that believes it is
the last one checkpoint and remove files another still has mapped (an export while
recording has ended in a bus error), and at worst corrupt the database.

So the service exports here: its writer is flushed first, then a spawned child
opens the database on its own, writes the files and answers with the row counts.
The web server's interpreter also stays free of the export's work.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Collection
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

#: How long the child may take to answer before it is stopped (s): a study of many
#: millions of samples takes minutes.
EXPORT_TIMEOUT_S = 3600.0


class ExportProcessError(RuntimeError):
    """The export's process failed or ended without an answer (its message says why)."""


def export_in_child(
    url: str,
    out_dir: str | os.PathLike[str],
    *,
    files: Collection[str] | None = None,
    fmt: str = "csv",
    timeout_s: float = EXPORT_TIMEOUT_S,
) -> dict[str, int]:
    """Export the database at ``url`` into ``out_dir`` in a child process; rows per file.

    ``files`` and ``fmt`` as for ``backend.export.export_store``. A ``ValueError``
    in the child (an unknown file, a bad format) is raised here as one; any other
    failure as ``ExportProcessError``.
    """
    ctx = multiprocessing.get_context("spawn")
    receiver, sender = ctx.Pipe(duplex=False)
    proc = ctx.Process(
        target=_export,
        args=(url, str(out_dir), None if files is None else list(files), fmt, sender),
        name="soalab-export",
        daemon=True,
    )
    proc.start()
    sender.close()
    try:
        if not receiver.poll(timeout_s):
            raise ExportProcessError(f"the export took longer than {timeout_s:g} s")
        kind, payload = receiver.recv()
    except EOFError:
        proc.join(5.0)
        raise ExportProcessError(
            f"the export's process ended without an answer (exit code {proc.exitcode})"
        ) from None
    finally:
        receiver.close()
        proc.join(10.0)
        if proc.is_alive():
            proc.kill()
            proc.join(5.0)
    if kind == "ok":
        return dict(payload)
    if kind == "value":
        raise ValueError(payload)
    raise ExportProcessError(payload)


def _export(url: str, out_dir: str, files: list[str] | None, fmt: str, answer: Connection) -> None:
    """The child: export with an engine of its own and send ``(kind, payload)`` back."""
    reply: tuple[str, Any]
    try:
        from backend.export import export_engine  # noqa: PLC0415 (in the child only)
        from backend.storage.db import make_engine  # noqa: PLC0415

        engine = make_engine(url)
        try:
            reply = ("ok", export_engine(engine, Path(out_dir), files=files, fmt=fmt))
        finally:
            engine.dispose()
    except ValueError as exc:
        reply = ("value", str(exc))
    except BaseException as exc:
        reply = ("error", f"{type(exc).__name__}: {exc}")
    answer.send(reply)
    answer.close()
