"""The paper's Tables 4 and 5 (and Table 1's AEGIS/IDQL-Sauté rows) from a sweep's MLflow runs,
and the same layout by `uniform_weights` for the uniform-weight control (no paper counterpart).

Two pure steps, testable without MLflow, and one reader:
    runs (JobRun) --build.build_table--> ResultTable --render.render_md / _latex / _csv--> text
    `read.read_job_runs`: a sweep's job runs, through `aegis.tracking`, the only MLflow part.

A reader beside the applications: it may import `aegis.tracking`, `aegis.episodes`, `aegis.intervals` and `aegis.errors`; the
CLI, `aegis.report` and `aegis.curves` import it, never the sweep or study package. The names below are re-exported for callers
that want one import.
"""

from aegis.tables.build import (AVERAGE, BY_CHOICES, DEFAULT_BUDGET, FINISHED, GAP, NO_FEASIBLE,  # noqa: F401
                                PAPER_METHOD, PAPER_TABLE, PAPER_TABLE_NAME, AverageCell, Cell,
                                JobRun, ResultTable, Stat, build_table, canonical_number,
                                level_label, select_runs)
from aegis.tables.read import job_run, read_episodes, read_job_runs, search_job_runs  # noqa: F401
from aegis.tables.render import (RENDERERS, average_texts, cell_texts, format_interval,  # noqa: F401
                                 format_stat, legend, markdown_table, notes_text, render_csv,
                                 render_latex, render_md)
