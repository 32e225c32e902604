"""Reports: what a sweep found, read from the database and never written to it.

    data         one SQL query for the memberships, one for every finished run's summary, and
                 evaluation curves only for the settings a figure draws
    selection    setting scores, best settings, sensitivity curves (the study's definitions)
    uncertainty  standard errors, seeded bootstrap intervals, best-setting win probabilities
    curves       learning curves: per-run smoothing, then the mean and its band over runs
    tables       the same rows as a terminal table, Markdown, LaTeX, CSV or JSON
    figures      sensitivity and learning-curve figures (matplotlib, no display needed)
    thesis       the study's best-setting tables (shipped as data) beside ours
    catalogue    the study's figures as data, and drawing one from the database
    export       runs, evaluations, episodes and diagnostics as flat tables (CSV, Parquet, aectl.api)
    tensorboard  the same runs as TensorBoard event files (tfevents: the file format itself)

``docs/reports.md`` states the definitions; the command line lives in ``aectl/commands/reports.py``.
"""

from aectl.reports.data import ReportError, Selection, load_study, open_database, reading

__all__ = ["ReportError", "Selection", "load_study", "open_database", "reading"]
