"""`miucb experiment NAME`: the paper's experiments and parameter sweeps, run in-process.

An *experiment* (the registry `EXPERIMENTS`, in registry.py) is a base team file, a list of
*configurations* (scenario overrides such as the number of scouts), a list of *methods* (scenario
overrides such as the objective), a metric and a default number of runs. Every (configuration,
method, seed) is one run of `deploy.simulate.simulate` in a worker process (spawned, never
forked), or with `--cluster` in a dask.distributed worker. Runs are appended to DIR/runs.jsonl
as they finish; a run already there (same configuration, method, seed and scenario hash) is not
redone, so an interrupted experiment resumes and a larger `--runs` extends one. At the end come
DIR/runs.csv, DIR/summary.json, a table and figures.

`composition --team FILE` is not in the registry: its Experiment is made from the team file when
the command runs (composition.py), the first k of the file's task robots also scouts, and it
reports, besides the usual, which composition is best per method and how sure that is (an
experiment's `choose` metrics: report.py, `stats.best_share`).

Seeds. Evaluation uses seeds `seed_base + 0 .. runs-1` with `seed_base` 10,000 by default. Seeds
1000-9999 are reserved for tuning (choosing delta, budgets, ...): results on them must not be
reported. The same seed gives every method the same targets, so comparisons are paired by seed.

Adding a method: one line in `ALL_METHODS`, name + scenario overrides. A method whose
`mission.objective` the core does not accept yet (not in `MissionSpec`'s `objective` Literal) is
left out silently and appears once the core accepts it.

The modules: registry (the experiments and methods), composition (the study of any team
file), plan (cells, scenario hashes, the run record), store (runs.jsonl, the DIR lock,
runs.csv), runner (the worker processes), cluster (`--cluster`: the same runs on dask),
processes (`--processes K` through `miucb up`), report (summary.json, the table), figures
(matplotlib) and command (the arguments and `run_experiment`). This package re-exports what
the rest of deploy and the tests use.
"""

from __future__ import annotations

from .command import add_arguments, run_experiment
from .plan import COMPARED_KEYS, confirmed_over_time, plan_cells, scenario_hash
from .processes import compare_results
from .registry import (
    ALL_METHODS,
    EVAL_SEED_BASE,
    EXPERIMENTS,
    TUNING_SEEDS,
    Configuration,
    Experiment,
    Method,
    methods,
    objective_available,
    register,
    registry_text,
    scouts,
    team_path,
)
from .report import format_table, summarize
from .runner import progress_line, run_task
from .store import CSV_FIELDS

__all__ = [
    "EVAL_SEED_BASE", "TUNING_SEEDS", "Method", "ALL_METHODS", "methods", "objective_available",
    "Configuration", "Experiment", "EXPERIMENTS", "register", "scouts", "scenario_hash",
    "plan_cells", "run_task", "summarize", "format_table", "compare_results", "add_arguments",
    "run_experiment", "COMPARED_KEYS", "CSV_FIELDS", "confirmed_over_time", "progress_line",
    "registry_text", "team_path",
]
