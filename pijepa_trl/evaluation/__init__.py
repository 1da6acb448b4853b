"""Open- and closed-loop evaluation, the paper's tables and figures, and the main job."""

from pijepa_trl.evaluation.closed_loop import ClosedLoopResult, closed_loop_table, run_closed_loop
from pijepa_trl.evaluation.latency import StageTimer, measure_latency
from pijepa_trl.evaluation.methods import METHODS, build_methods
from pijepa_trl.evaluation.open_loop import (
    OpenLoopBatch,
    OpenLoopResult,
    build_open_loop_batch,
    plan_to_poses,
    run_open_loop,
)
from pijepa_trl.evaluation.tables import csv_rows, latency_table, markdown_table, write_csv

__all__ = [
    "METHODS",
    "ClosedLoopResult",
    "OpenLoopBatch",
    "OpenLoopResult",
    "StageTimer",
    "build_methods",
    "build_open_loop_batch",
    "closed_loop_table",
    "csv_rows",
    "latency_table",
    "markdown_table",
    "measure_latency",
    "plan_to_poses",
    "run_closed_loop",
    "run_open_loop",
    "write_csv",
]
