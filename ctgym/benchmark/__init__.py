"""``ctgym benchmark``: every policy on equal terms over samples and seeds, locally or on Ray.

``run_benchmark`` plans the (policy, sample, seed) episodes, runs the ones not yet finished
(``executors``: local processes or Ray tasks, one episode each), keeps every finished episode on
disk (``store``) and writes ``results.csv``, ``report.md``, ``report.html`` (the same tables and
figures, self-contained) and the figures (``report``).
"""

from ctgym.benchmark.core import WHOLE_SPHERE_BUDGET, metric_names, parse_budget_curve, parse_sweep, run_benchmark
from ctgym.benchmark.episode import TOUR, EpisodeTask, run_task
from ctgym.benchmark.executors import EXECUTORS, execute, ray_available

__all__ = [
    "EXECUTORS",
    "TOUR",
    "WHOLE_SPHERE_BUDGET",
    "EpisodeTask",
    "execute",
    "metric_names",
    "parse_budget_curve",
    "parse_sweep",
    "ray_available",
    "run_benchmark",
    "run_task",
]
