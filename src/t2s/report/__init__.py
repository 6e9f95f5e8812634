"""Reports: the paper's Table I from stored runs, and the plots people would rather see.

``write_report(runs, out)`` writes ``report.md`` (FWT / NBT / AUC per suite and algorithm,
mean ± standard error over runs that share both) and PNGs: each run's success matrix,
the current task's learning curves, and for T2S the shared / specific tokens per task and
layer and the trainable fraction of the active tokens. It keeps a copy of each run it read
(``stored_runs(report_dir)``), so a report can be rewritten or extended without the runs.
"""

from t2s.report.report import stored_runs, with_runs_for_their_copies, write_report

__all__ = ["stored_runs", "with_runs_for_their_copies", "write_report"]
