"""Sweeps: the cross product of config lists from a TOML spec, each run a `koi-sb3 train` run directory.

A spec names the lists to cross (``[grid]``), the settings every run shares (``[fixed]``), the
protocol preset and the output root. Every key under ``[grid]`` and ``[fixed]`` is a
:class:`koi_sb3.runs.config.TrainConfig` field, type-checked as ``--set`` values are::

    root = "runs/sweeps/drawer"      # relative to the working directory
    protocol = "paper"               # the preset the other fields go on top of
    workers = 2                      # local processes, one thread each (default: the cores); Ray ignores it

    [grid]
    task = ["drawer-open-v3", "bin-picking-v3"]
    method = ["koi", "rot"]
    seed = [0, 1, 2]

    [fixed]
    steps = 100000
    eval_every = 10000

Several grids, ``[[grid]]`` tables, give the union of their cross products (KOI and ROT on four tasks,
say, and two more rewards on two of them); a run two grids share is one run.

A run lives in ``ROOT/TASK/METHOD-SETTING/seedS``, where SETTING is a stable hash of the
resolved config without its seed: the seeds of one setting sit side by side, and a changed
setting (any field, the budget too) gets a new directory instead of reusing an old one.
Finished runs are skipped, interrupted ones resume from their checkpoint, and a failing run
leaves its traceback in ``error.txt`` without stopping the others.

Runs execute on a local process pool (``backend="local"``) or as one Ray task each
(``backend="ray"``, with ``pip install 'koi-sb3[ray]'``): Ray's scheduler places them by their
CPU and GPU requests; on a cluster the output root must be a path every node shares.

Example:
    >>> spec = SweepSpec.from_dict({"grid": {"seed": [0, 1]}, "fixed": {"steps": 100}}, name="demo")
    >>> [(run.config.seed, run.run_dir.name) for run in spec.runs()]
    [(0, 'seed0'), (1, 'seed1')]
    >>> spec.runs()[0].run_dir.parent == spec.runs()[1].run_dir.parent
    True
"""

from __future__ import annotations

import ctypes
import hashlib
import itertools
import json
import os
import signal
import sys
import time
import tomllib
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

from koi_sb3._files import atomic_write_text
from koi_sb3.runs.config import PROTOCOLS, TrainConfig, checked_field_value, config_for_protocol, config_from_json

__all__ = ["BACKENDS", "RunOutcome", "SweepRun", "SweepSpec", "SweepSummary", "execute_run", "load_spec",
           "run_status", "run_sweep", "setting_id", "summarise_sweep"]

Backend = Literal["local", "ray"]
BACKENDS: tuple[str, ...] = ("local", "ray")
SPEC_KEYS: tuple[str, ...] = ("root", "protocol", "workers", "grid", "fixed")
RunStatus = Literal["new", "partial", "done", "failed"]
# Operational fields and learner settings: they change how a run executes, not what it computes, so not its
# directory.
_NOT_IN_SETTING = ("seed", "keep_replay_buffer", "checkpoint_every")
_NOT_IN_LEARNER_SETTING = ("torch_threads", "device")
# One thread per run for every numerical library: with one run per core, more threads only fight.
THREAD_VARIABLES = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def setting_id(config: TrainConfig) -> str:
    """8 hex digits of a hash of the resolved config without the seed (and how it executes).

    Example:
        >>> setting_id(TrainConfig(seed=0)) == setting_id(TrainConfig(seed=5)) != setting_id(TrainConfig(steps=7))
        True
    """
    # Fields at their default are left out, so a field added to TrainConfig later (at a default
    # that keeps the old behaviour) leaves existing settings, and their directories, where they are.
    defaults = TrainConfig().to_json()
    data = {key: value for key, value in config.to_json().items()
            if key not in _NOT_IN_SETTING and value != defaults[key]}
    if "learner_kwargs" in data:
        data["learner_kwargs"] = {k: v for k, v in data["learner_kwargs"].items() if k not in _NOT_IN_LEARNER_SETTING}
        if not data["learner_kwargs"]:
            del data["learner_kwargs"]
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:8]


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its resolved config, its directory and the label its summary row gets."""

    config: TrainConfig
    run_dir: Path
    label: str


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep spec (see the module docstring); build one with :func:`load_spec` or :meth:`from_dict`."""

    root: Path
    protocol: str = "paper"
    grids: tuple[dict[str, tuple[Any, ...]], ...] = ({},)
    fixed: dict[str, Any] = field(default_factory=dict)
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)

    @classmethod
    def from_dict(cls, data: dict[str, Any], name: str = "sweep", source: str = "the spec") -> SweepSpec:
        """Check and parse a spec's table; ``name`` gives the default root ``runs/sweeps/NAME``."""
        unknown = sorted(set(data) - set(SPEC_KEYS))
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {', '.join(unknown)}; a spec has {', '.join(SPEC_KEYS)}")
        protocol = data.get("protocol", "paper")
        if protocol not in PROTOCOLS:
            raise ValueError(f"{source}: unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
        workers = data.get("workers", os.cpu_count() or 1)
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
            raise ValueError(f"{source}: `workers` takes an integer >= 1; got {workers!r}")
        grid_tables, fixed_table = data.get("grid", {}), data.get("fixed", {})
        if isinstance(grid_tables, dict):
            grid_tables = [grid_tables]
        if not isinstance(grid_tables, list) or not grid_tables or not all(isinstance(t, dict) for t in grid_tables):
            raise ValueError(f"{source}: [grid] must be a table of config fields, or [[grid]] several; "
                             f"got {grid_tables!r}")
        if not isinstance(fixed_table, dict):
            raise ValueError(f"{source}: [fixed] must be a table of config fields; got {fixed_table!r}")
        grids = tuple(_checked_grid(table, source) for table in grid_tables)
        fixed: dict[str, Any] = {}
        for key, value in fixed_table.items():
            if any(key in grid for grid in grids):
                raise ValueError(f"{source}: `{key}` is in both [grid] and [fixed]; keep it in one")
            try:
                fixed[key] = checked_field_value(key, value)
            except ValueError as error:
                raise ValueError(f"{source}: [fixed] {error}") from None
        if any("protocol" in grid for grid in grids) or "protocol" in fixed:
            raise ValueError(f"{source}: set the protocol with the top-level `protocol` key, not in [grid] or [fixed]")
        spec = cls(root=Path(data.get("root", Path("runs") / "sweeps" / name)), protocol=protocol, grids=grids,
                   fixed=fixed, workers=workers)
        try:
            runs = spec.runs()  # every combination must be a valid config (an unknown method, say)
            from koi_sb3.suites import get_suite

            for run in runs:  # each suite checks its task, protocol, observation mode and features
                get_suite(run.config.suite).check(run.config)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None
        return spec

    def runs(self) -> list[SweepRun]:
        """Every combination of each grid, in the spec's order (the last key varies fastest); a run an earlier
        grid has is not repeated."""
        runs: dict[Path, SweepRun] = {}
        for grid in self.grids:
            keys = list(grid)
            combinations = list(itertools.product(*(grid[key] for key in keys)))
            directories = set()
            for values in combinations:
                chosen = dict(zip(keys, values, strict=True))
                settings = {"torch_threads": 1, **self.fixed, **chosen}
                config = config_for_protocol(self.protocol, **settings)
                setting = f"{config.method}-{setting_id(config)}"
                varied = " ".join(f"{key}={_show(value)}" for key, value in chosen.items()
                                  if key not in ("task", "method", "seed"))
                run_dir = self.root / config.task / setting / f"seed{config.seed}"
                directories.add(run_dir)
                runs.setdefault(run_dir, SweepRun(config, run_dir, f"{config.method} {varied}".strip()))
            if len(directories) != len(combinations):
                raise ValueError("two runs of the grid resolve to the same config: a [grid] list repeats a value")
        return list(runs.values())


def _checked_grid(table: dict[str, Any], source: str) -> dict[str, tuple[Any, ...]]:
    """One ``[grid]`` table's lists, each value type-checked as its config field."""
    grid: dict[str, tuple[Any, ...]] = {}
    for key, values in table.items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"{source}: [grid] {key} takes a non-empty list of values; got {values!r}")
        try:
            grid[key] = tuple(checked_field_value(key, value) for value in values)
        except ValueError as error:
            raise ValueError(f"{source}: [grid] {error}") from None
    return grid


def _show(value: Any) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def load_spec(path: str | os.PathLike[str]) -> SweepSpec:
    """Read and check a TOML sweep spec; errors name the file and what it accepts."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sweep spec {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is not valid TOML: {error}") from None
    return SweepSpec.from_dict(data, name=path.stem, source=str(path))


def run_status(run_dir: str | os.PathLike[str]) -> RunStatus:
    """``done`` (final_model.zip), ``failed`` (error.txt), ``partial`` (a checkpoint to resume) or ``new``."""
    run_dir = Path(run_dir)
    if (run_dir / "final_model.zip").is_file():
        return "done"
    if (run_dir / "error.txt").is_file():
        return "failed"
    if (run_dir / "checkpoints" / "state.json").is_file():
        return "partial"
    return "new"


@dataclass(frozen=True)
class RunOutcome:
    """What became of one run: ``done``, ``skipped`` (finished before) or ``failed`` (with the error's last line)."""

    run_dir: str
    status: Literal["done", "skipped", "failed"]
    error: str | None = None
    seconds: float = 0.0
    final_success: float | None = None


def execute_run(config_data: dict[str, Any], run_dir: str) -> RunOutcome:
    """Train one run (resuming it if it has a checkpoint); a failure is written to ``RUN_DIR/error.txt``.

    A module-level function of plain arguments, so that a process pool and Ray can ship it.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    from koi_sb3.runs.pipeline import train

    path = Path(run_dir)
    if (path / "final_model.zip").is_file():
        return RunOutcome(run_dir, "skipped")
    start = time.time()
    try:
        result = train(config_from_json(config_data), path, resume=(path / "checkpoints" / "state.json").is_file())
    except Exception as error:  # one failing run must not stop the sweep
        path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path / "error.txt", traceback.format_exc())
        return RunOutcome(run_dir, "failed", f"{type(error).__name__}: {error}", time.time() - start)
    (path / "error.txt").unlink(missing_ok=True)
    final = result.final_evaluation
    return RunOutcome(run_dir, "done", None, time.time() - start, None if final is None else final.success_rate)


def run_sweep(runs: Sequence[SweepRun], *, backend: Backend = "local", workers: int = 2,
              address: str | None = None, gpus_per_run: float = 0.0,
              on_finish: Callable[[RunOutcome], None] | None = None) -> list[RunOutcome]:
    """Execute the runs that are not done; returns an outcome per run (finished runs as ``skipped``).

    ``local``: a pool of ``workers`` spawned processes, one thread each. ``ray``: one task per run
    with 1 CPU and ``gpus_per_run`` GPUs on the cluster at ``address`` (``"auto"``: the one this
    machine belongs to; None: a local Ray, or the one already initialised in this process).
    ``on_finish`` is called with each outcome as it arrives.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    outcomes: list[RunOutcome] = []

    def finished(outcome: RunOutcome) -> None:
        outcomes.append(outcome)
        if on_finish is not None:
            on_finish(outcome)

    todo = []
    for run in runs:
        if run_status(run.run_dir) == "done":
            finished(RunOutcome(str(run.run_dir), "skipped"))
        else:
            todo.append((run.config.to_json(), str(run.run_dir.resolve())))
    if not todo:
        return outcomes
    if backend == "ray":
        _run_on_ray(todo, address, gpus_per_run, finished)
    else:
        _run_on_pool(todo, workers, finished)
    return outcomes


def _failed_outside(run_dir: str, error: BaseException) -> RunOutcome:
    """A run whose worker died before it could record its own error."""
    path = Path(run_dir)
    path.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path / "error.txt", "".join(traceback.format_exception(error)))
    return RunOutcome(run_dir, "failed", f"{type(error).__name__}: {error}")


def _stop_with_parent(parent_pid: int) -> None:
    """Pool initializer: a worker is sent SIGTERM when the sweep's process dies (Linux), so that a stopped
    sweep leaves no run going on in the background, appending to run directories a new sweep reuses."""
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None).prctl(pr_set_pdeathsig, signal.SIGTERM)
    if os.getppid() != parent_pid:  # the parent died before the line above took effect
        os._exit(1)


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` spawned processes, one thread each, that stop when this process does.

    Example (usage, not run as a doctest)::

            with worker_pool(1) as pool:
                pool.submit(sum, [1, 2]).result()
            # 3
    """
    if workers < 1:
        raise ValueError(f"`workers` must be >= 1, got {workers}")
    for variable, value in THREAD_VARIABLES.items():  # spawned children inherit them before numpy loads
        os.environ.setdefault(variable, value)
    return ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_stop_with_parent,
                               initargs=(os.getpid(),))


def _run_on_pool(todo: list[tuple[dict[str, Any], str]], workers: int,
                 finished: Callable[[RunOutcome], None]) -> None:
    with worker_pool(workers) as pool:
        futures = {pool.submit(execute_run, config, run_dir): run_dir for config, run_dir in todo}
        for future in as_completed(futures):
            try:
                finished(future.result())
            except Exception as error:  # a worker that died: the pool reports it here
                finished(_failed_outside(futures[future], error))


def _run_on_ray(todo: list[tuple[dict[str, Any], str]], address: str | None, gpus_per_run: float,
                finished: Callable[[RunOutcome], None]) -> None:
    try:
        import ray
    except ImportError:
        raise RuntimeError("backend 'ray' needs Ray: pip install 'koi-sb3[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    task = ray.remote(execute_run).options(num_cpus=1, num_gpus=gpus_per_run, max_retries=0,
                                           runtime_env={"env_vars": THREAD_VARIABLES})
    pending = {task.remote(config, run_dir): run_dir for config, run_dir in todo}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        run_dir = pending.pop(ready[0])
        try:
            finished(ray.get(ready[0]))
        except Exception as error:  # the task's process died: Ray reports it here
            finished(_failed_outside(run_dir, error))


@dataclass(frozen=True)
class SweepSummary:
    """What :func:`summarise_sweep` finds: the table's ``records``, the ``comparisons`` asked for, the runs that
    ``failed`` (each with its error's last line), and how many runs have ``finished`` of the spec's ``runs``."""

    records: list[dict[str, Any]]
    comparisons: list[dict[str, Any]]
    failed: list[tuple[SweepRun, str]]
    finished: int
    runs: int


def summarise_sweep(spec: SweepSpec, write: bool = True, compare: Sequence[tuple[str, str]] = (),
                    finished_only: bool = False, reps: int = 2000) -> SweepSummary:
    """The summary table's records (:func:`koi_sb3.runs.summary.summarise_runs`) over the spec's runs so far, each
    with the IQMs of its scores over its *finished* seeds (``intervals``: :func:`koi_sb3.runs.statistics.\
record_intervals`; ``finished_seed_ids``): a run still going would count its last evaluation as its final one.
    Each ``(method, baseline)`` of ``compare`` adds the probability of improvement per task on final success and
    on the mean over the evaluations, deployed and actor alone, over finished runs
    (:func:`koi_sb3.runs.statistics.compare_records`). ``finished_only``: the records too hold finished runs only.
    With ``write``, ROOT/summary.json and ROOT/learning_curves.png.
    """
    from koi_sb3.runs.statistics import SCORES, compare_records, record_intervals
    from koi_sb3.runs.summary import report_steps_for, summarise_runs

    runs = spec.runs()
    statuses = {run.run_dir: run_status(run.run_dir) for run in runs}
    groups: dict[tuple[str, str], list[Path]] = {}
    finished_groups: dict[tuple[str, str], list[Path]] = {}
    for run in runs:
        groups.setdefault((run.config.task, run.label), []).append(run.run_dir)
        if statuses[run.run_dir] == "done":
            finished_groups.setdefault((run.config.task, run.label), []).append(run.run_dir)
    report_steps = report_steps_for(max(run.config.steps for run in runs))
    finished_records = summarise_runs(finished_groups, report_steps)
    records = summarise_runs(finished_groups if finished_only else groups, report_steps)
    finished_by_key = {(r["task"], r["method"]): r for r in finished_records}
    for record in records:
        done = finished_by_key.get((record["task"], record["method"]))
        record["finished_seed_ids"] = [] if done is None else done["seed_ids"]
        record["intervals"] = (record_intervals(done, reps=reps) if done is not None
                               else dict.fromkeys(SCORES))
    comparisons = [row for method, baseline in compare for score in SCORES.values()
                   for row in compare_records(finished_records, method, baseline, score=score, reps=reps)]
    failed = []
    for run in runs:
        if statuses[run.run_dir] == "failed":
            lines = (run.run_dir / "error.txt").read_text().strip().splitlines()
            failed.append((run, lines[-1] if lines else "unknown error"))
    finished = sum(status == "done" for status in statuses.values())
    if write and records:
        from koi_sb3.runs.plots import plot_learning_curves

        spec.root.mkdir(parents=True, exist_ok=True)
        labels = {run.run_dir: run.label for run in runs}
        evaluated = [run.run_dir for run in runs if (run.run_dir / "evaluations.csv").is_file()]
        plot_learning_curves(evaluated, spec.root / "learning_curves.png", spec.root / "learning_curves.csv",
                             label_of=lambda run_dir, _: labels[run_dir])
        payload = {"records": records, "comparisons": comparisons, "runs": {"finished": finished, "in_spec": len(runs)},
                   "failed": [{"run_dir": str(run.run_dir), "error": error} for run, error in failed]}
        atomic_write_text(spec.root / "summary.json", json.dumps(payload, indent=1) + "\n")
    return SweepSummary(records, comparisons, failed, finished, len(runs))

