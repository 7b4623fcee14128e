"""``soalab analyze``: the paper's analyses (RQ1–RQ6) from an export, from this lab or another.

One concept per module:

- ``load``: read an export (folder or zip; CSV, or Parquet where present), check
  its files, columns and codebook version. Trial-level files only: samples.csv
  is never read.
- ``selection``: which trials, rounds and answers each analysis uses, and why the
  others are left out ("what was used").
- ``rq``: the computations RQ1–RQ6, with scipy and scikit-posthocs.
- ``figures``: the figures, with matplotlib (headless, no pyplot).
- ``report``: the self-contained ``report.html``.
- ``run``: the whole analysis of one export into a report folder
  (``report.html``, ``figures/``, ``tables/``, ``results.json``).
- ``synthetic``: a synthetic study in a real database, for the benchmark and tests.
- ``bench``: ``soalab bench analyze``.
"""

from backend.analysis.load import AnalysisInputError, load_export
from backend.analysis.run import analyze_export

__all__ = ["AnalysisInputError", "analyze_export", "load_export"]
