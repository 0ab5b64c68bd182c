"""The paper's scaling study (section 4, Fig. 4): :mod:`~snagstudio.scaling.runs` builds and solves the runs,
:mod:`~snagstudio.scaling.slopes` fits their slopes and draws the panels; ``snagstudio scaling``
(:mod:`snagstudio.cmd_scaling`) runs both."""

from snagstudio.scaling.runs import NODE_SETS, PANELS, build_jobs, column, read_csv, run_job, run_study, snag_pattern, write_csv
from snagstudio.scaling.slopes import (
    CLAIMS,
    SLOPE_TOL,
    fit_slope,
    panel_series,
    plot_panels,
    slope_table,
    slopes_markdown,
    verdict,
    x_value,
)

__all__ = [
    "CLAIMS",
    "NODE_SETS",
    "PANELS",
    "SLOPE_TOL",
    "build_jobs",
    "column",
    "fit_slope",
    "panel_series",
    "plot_panels",
    "read_csv",
    "run_job",
    "run_study",
    "slope_table",
    "slopes_markdown",
    "snag_pattern",
    "verdict",
    "write_csv",
    "x_value",
]
