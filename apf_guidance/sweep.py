"""The sweep runner: many independent, pure jobs on one executor, results kept as they arrive.

An I/O shell around a pure per-job function ``fn(job) -> dict``, used by the benchmarks and sweeps in
``tools/``. Three executors:

* ``serial``: in this process, one job after another (debugging, profiling, one core);
* ``local`` (default): a ``dask.distributed.LocalCluster`` of worker processes on 127.0.0.1;
* ``remote``: an existing Dask cluster by its scheduler address (``tcp://HOST:8786``), started with
  ``dask scheduler`` / ``dask worker``, dask-ssh, dask-jobqueue or the Dask Kubernetes operator
  (commands in docs/science.md).

Results are the same whichever executor runs them: each row is a function of its job alone, is
normalised to JSON builtins the same way on every path, and comes back in job order, never in completion
order. With ``results_path`` every row is appended to a JSON-lines file (one ``{"key", "row"}`` object a
line, flushed) the moment it arrives, so an interrupted sweep resumes where it stopped: jobs whose key is
already in the file are not run again. A worker that dies mid-task loses nothing: the Dask scheduler
re-runs its tasks on another worker (and a LocalCluster's nanny restarts it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Literal

import numpy as np

ExecutorKind = Literal["serial", "local", "remote"]


@dataclass(frozen=True)
class ExecutorSpec:
    """Where a sweep runs: ``serial``, a ``local`` cluster of ``workers`` processes, or ``remote`` at
    ``address``."""

    kind: ExecutorKind = "local"
    workers: int = 2
    address: str | None = None

    def __post_init__(self) -> None:
        if self.kind == "remote" and not self.address:
            raise ValueError("a remote executor needs the scheduler address, e.g. tcp://HOST:8786")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1 (got {self.workers})")

    @property
    def label(self) -> str:
        if self.kind == "serial":
            return "serial (1 process)"
        if self.kind == "local":
            return f"local Dask cluster, {self.workers} worker processes"
        return f"Dask cluster at {self.address}"


@dataclass(frozen=True)
class SweepOutcome:
    """Rows in job order; how many were computed now and how many were read back from the results file;
    wall time and the CPU time the executor's processes spent (this process for serial, the workers for
    Dask), which on a shared machine says more than the wall time."""

    rows: list[dict]
    computed: int
    reused: int
    wall_s: float
    cpu_s: float
    start_s: float = 0.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The executor options every sweep tool shares: --serial, --workers, --scheduler, --results."""
    g = parser.add_argument_group("executor (apf_guidance/sweep.py)")
    g.add_argument("--serial", action="store_true", help="run every job in this process, one after another")
    g.add_argument("--workers", "--processes", type=int, default=os.cpu_count() or 1,
                   help="worker processes of the local Dask cluster (default: the number of cores)")
    g.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="run on an existing Dask cluster at this scheduler address instead of a local one")
    g.add_argument("--results", type=Path, metavar="FILE.jsonl",
                   help="append every result to this JSON-lines file as it arrives; rerunning with the same "
                        "file resumes, computing only the jobs not in it")


def spec_from_args(args: argparse.Namespace) -> ExecutorSpec:
    if args.serial and args.scheduler:
        raise SystemExit("--serial and --scheduler exclude each other")
    if args.serial:
        return ExecutorSpec("serial", 1)
    if args.scheduler:
        return ExecutorSpec("remote", args.workers, args.scheduler)
    return ExecutorSpec("local", args.workers)


def _builtin(x: Any) -> Any:
    """JSON ``default`` hook: numpy scalars and arrays, dataclasses and paths as builtins."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return dataclasses.asdict(x)
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON-serialisable: {type(x).__name__}")


def normalise_row(row: dict) -> dict:
    """The row as JSON would give it back (builtins only; floats exact, NaN and inf kept), so a computed
    row and one read from a results file are equal."""
    return json.loads(json.dumps(row, default=_builtin, allow_nan=True))


def job_key(fn: Callable, job: Any) -> str:
    """A stable name of (function, job): what the results file matches on when resuming."""
    return f"{fn.__qualname__}:{json.dumps(job, default=_builtin, sort_keys=True, allow_nan=True)}"


def read_results(path: Path) -> dict[str, dict]:
    """Rows already in a results file, by key. A last line cut short by an interruption is dropped (and
    truncated from the file, so the next append starts on a clean line)."""
    if not path.exists():
        return {}
    done: dict[str, dict] = {}
    good_bytes = 0
    with path.open("rb") as f:
        for line in f:
            if not line.endswith(b"\n"):        # written in part: even if it parses, it is cut below
                break
            try:
                rec = json.loads(line)
                done[rec["key"]] = rec["row"]
            except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError):
                break
            good_bytes += len(line)
    if good_bytes != path.stat().st_size:
        with path.open("r+b") as f:
            f.truncate(good_bytes)
    return done


class Sweep:
    """An open executor (a Dask client, or nothing for serial) that runs one or more sweeps.

    ``by_value``: modules whose functions the workers cannot import (the ``tools/`` scripts imported by
    other scripts), pickled by value instead of by name.
    """

    def __init__(self, spec: ExecutorSpec, by_value: Iterable[ModuleType] = ()):
        self.spec = spec
        self._by_value = tuple(by_value)
        self._cluster = None
        self.client = None
        self.start_s = 0.0          # how long the cluster took to come up (or to connect)

    def __enter__(self) -> Sweep:
        if self.spec.kind == "serial":
            return self
        try:
            import cloudpickle
            from dask.distributed import Client, LocalCluster
        except ImportError as e:
            raise SystemExit(f"{e}: the Dask executors need pip install -e '.[sweep]' (or run with --serial)") from e

        for m in self._by_value:
            cloudpickle.register_pickle_by_value(m)
        t0 = time.perf_counter()
        if self.spec.kind == "local":
            self._cluster = LocalCluster(n_workers=self.spec.workers, threads_per_worker=1, processes=True,
                                         host="127.0.0.1",
                                         dashboard_address="127.0.0.1:0")  # its HTTP server on any free port
            self.client = Client(self._cluster)
        else:
            self.client = Client(self.spec.address)
        self.start_s = time.perf_counter() - t0
        return self

    def __exit__(self, *exc) -> None:
        if self.client is not None:
            self.client.close()
        if self._cluster is not None:
            self._cluster.close()
        self.client = self._cluster = None

    def run(self, fn: Callable[[Any], dict], jobs: Sequence[Any], results_path: Path | None = None,
            desc: str = "", on_result: Callable[[Any, dict], None] | None = None) -> SweepOutcome:
        """``[fn(job) for job in jobs]`` (normalised rows, in job order) on this executor.

        Jobs whose key is in ``results_path`` are read back, not run; new rows are appended as they arrive.
        ``on_result(job, row)`` is called for each new row (after it is written), in completion order.
        """
        from tqdm import tqdm

        t0, cpu0 = time.perf_counter(), self._cpu_s()
        keys = [job_key(fn, j) for j in jobs]
        done = read_results(results_path) if results_path is not None else {}
        rows: dict[str, dict] = {k: done[k] for k in keys if k in done}
        reused = len(rows)
        todo = {k: j for k, j in zip(keys, jobs, strict=True) if k not in rows}  # duplicates run once
        out = None
        if results_path is not None and todo:
            results_path.parent.mkdir(parents=True, exist_ok=True)
            out = results_path.open("a", encoding="utf-8")
        bar = tqdm(total=len(set(keys)), initial=reused, desc=desc or fn.__name__, disable=None,
                   unit="job", smoothing=0.05)

        def arrived(key: str, row: dict) -> None:
            row = normalise_row(row)
            rows[key] = row
            if out is not None:
                out.write(json.dumps({"key": key, "row": row}, allow_nan=True) + "\n")
                out.flush()
            bar.update(1)
            if on_result is not None:
                on_result(todo[key], row)

        try:
            if self.spec.kind == "serial" or not todo:
                for key, job in todo.items():
                    arrived(key, fn(job))
            else:
                self._run_dask(fn, todo, arrived)
        except KeyboardInterrupt:
            kept = f"; {len(rows)} results are in {results_path}: rerun the same command to resume" \
                if results_path is not None else " (no --results file: nothing kept)"
            raise SystemExit(f"interrupted after {len(rows) - reused} new results{kept}") from None
        finally:
            bar.close()
            if out is not None:
                out.close()
        wall = time.perf_counter() - t0
        return SweepOutcome([rows[k] for k in keys], len(todo), reused, wall, self._cpu_s() - cpu0)

    def _cpu_s(self) -> float:
        """CPU seconds used so far by the processes that run the jobs (a worker restarted in between
        starts again from zero, so this is then a lower bound)."""
        if self.client is None:
            return time.process_time()
        return float(sum(self.client.run(time.process_time).values()))

    def _run_dask(self, fn: Callable, todo: dict[str, Any], arrived: Callable[[str, dict], None]) -> None:
        from dask.distributed import as_completed

        assert self.client is not None, "use Sweep as a context manager"
        items = list(todo.items())
        futures = dict(zip(self.client.map(fn, [job for _, job in items], pure=False),
                           (key for key, _ in items), strict=True))
        try:
            for fut, row in as_completed(futures, with_results=True):
                arrived(futures.pop(fut), row)
        finally:
            if futures:
                self.client.cancel(list(futures))


def run_sweep(fn: Callable[[Any], dict], jobs: Sequence[Any], spec: ExecutorSpec,
              results_path: Path | None = None, desc: str = "", by_value: Iterable[ModuleType] = ()) -> SweepOutcome:
    """One sweep on a fresh executor (see ``Sweep`` to run several on one cluster)."""
    with Sweep(spec, by_value) as sweep:
        return dataclasses.replace(sweep.run(fn, jobs, results_path, desc), start_s=sweep.start_s)


def describe(outcome: SweepOutcome, spec: ExecutorSpec) -> str:
    """One line for a tool's header: jobs, how many were resumed, wall time, executor."""
    n = len(outcome.rows)
    resumed = f", {outcome.reused} read back from the results file" if outcome.reused else ""
    per = f" ({outcome.cpu_s / outcome.computed:.2f} s CPU per computed job)" if outcome.computed else ""
    start = f" (+ {outcome.start_s:.1f} s to start the cluster)" if outcome.start_s else ""
    return (f"{n} jobs ({outcome.computed} computed{resumed}) in {outcome.wall_s:.1f} s wall{start}, "
            f"{outcome.cpu_s:.1f} s CPU{per} on {spec.label}")
