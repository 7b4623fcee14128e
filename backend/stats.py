"""Percentile summaries for the benchmarks and the live health figures."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def percentiles(
    values: npt.ArrayLike, *qs: float, with_max: bool = False
) -> dict[str, float | None]:
    """``{"p50": ..., "p99": ...}`` of ``values`` for each percentile in ``qs``.

    With ``with_max`` the maximum is added as ``"max"``. Every figure is None when
    there are no values (JSON-ready: no NaN).
    """
    arr = np.asarray(values, dtype=float)
    out: dict[str, float | None] = {
        f"p{q:g}": float(np.percentile(arr, q)) if arr.size else None for q in qs
    }
    if with_max:
        out["max"] = float(arr.max()) if arr.size else None
    return out
