"""What the sweep executors cost on this machine: Dask (apf_guidance/sweep.py) against Ray and serial.

Three numbers per executor, all with ``--workers`` worker processes on 127.0.0.1:

* start-up: from nothing to a cluster that has run one task (LocalCluster + Client; ``ray.init``);
* overhead per task: ``--empty`` tasks that return a small dict, wall time / count (what the executor adds
  to each job: scheduling, pickling, the result's trip back, and for Dask the runner's JSON line);
* the benchmark's own jobs: the first ``--scenarios`` of tools/bench_random.py x 3 variants, wall time
  against the same jobs run serially.

Ray is optional (``pip install ray``); without it only Dask and serial are measured.

    python tools/bench_sweep.py --workers 2 --empty 2000 --scenarios 8
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_random  # noqa: E402

from apf_guidance import sweep  # noqa: E402


def small(i: int) -> dict:
    """An empty job: what every executor must carry at least."""
    return {"i": i, "ok": True, "x": i * 0.5}


def dask_numbers(workers: int, empty: int, bench_jobs: list) -> dict:
    spec = sweep.ExecutorSpec("local", workers)
    t0 = time.perf_counter()
    with sweep.Sweep(spec, [bench_random]) as s, tempfile.TemporaryDirectory() as tmp:
        s.run(small, [-1])
        t_start = time.perf_counter() - t0
        out = s.run(small, list(range(empty)), Path(tmp) / "empty.jsonl")
        t_empty = out.wall_s
        rows = s.run(bench_random.run_one, bench_jobs).rows
        t_bench = time.perf_counter() - t0 - t_start - t_empty
    return {"start_s": t_start, "per_task_ms": 1e3 * t_empty / empty, "bench_s": t_bench, "rows": rows}


def ray_numbers(workers: int, empty: int, bench_jobs: list) -> dict | None:
    try:
        import ray
    except ImportError:
        return None
    tools = str(Path(__file__).resolve().parent)          # Ray's workers import bench_random by name
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (os.environ.get("PYTHONPATH"), tools) if p)
    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
             configure_logging=False)
    try:
        remote_small = ray.remote(num_cpus=1)(small)
        ray.get(remote_small.remote(-1))
        t_start = time.perf_counter() - t0

        def gather(refs: list) -> list:
            """Results as they arrive (as the Dask runner takes them), then back in job order."""
            index = {r: k for k, r in enumerate(refs)}
            out: list = [None] * len(refs)
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, num_returns=min(len(pending), 64), timeout=None)
                for r in ready:
                    out[index[r]] = sweep.normalise_row(ray.get(r))
            return out

        t1 = time.perf_counter()
        gather([remote_small.remote(i) for i in range(empty)])
        t_empty = time.perf_counter() - t1
        remote_run = ray.remote(num_cpus=1)(bench_random.run_one)
        t1 = time.perf_counter()
        rows = gather([remote_run.remote(j) for j in bench_jobs])
        t_bench = time.perf_counter() - t1
    finally:
        ray.shutdown()
    return {"start_s": t_start, "per_task_ms": 1e3 * t_empty / empty, "bench_s": t_bench, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--empty", type=int, default=2000, help="empty tasks for the per-task overhead")
    ap.add_argument("--scenarios", type=int, default=8, help="bench_random scenarios (x 3 variants)")
    ap.add_argument("--skip-ray", action="store_true")
    args = ap.parse_args(argv)
    jobs = bench_random.make_jobs(1, args.scenarios)
    load = lambda: " ".join(f"{x:.1f}" for x in os.getloadavg())  # noqa: E731
    print(f"{args.workers} workers, {args.empty} empty tasks, {len(jobs)} bench_random jobs; load before {load()}")
    t0 = time.perf_counter()
    serial_rows = sweep.run_sweep(bench_random.run_one, jobs, sweep.ExecutorSpec("serial")).rows
    t_serial = time.perf_counter() - t0
    print(f"serial      bench {t_serial:7.1f} s                                        load {load()}")
    results = {"dask": dask_numbers(args.workers, args.empty, jobs)}
    print(f"dask        start {results['dask']['start_s']:5.1f} s  overhead {results['dask']['per_task_ms']:6.2f} ms/task  "
          f"bench {results['dask']['bench_s']:7.1f} s ({t_serial / results['dask']['bench_s']:.2f}x serial)  "
          f"load {load()}")
    if not args.skip_ray:
        r = ray_numbers(args.workers, args.empty, jobs)
        if r is None:
            print("ray         not installed")
        else:
            results["ray"] = r
            print(f"ray         start {r['start_s']:5.1f} s  overhead {r['per_task_ms']:6.2f} ms/task  "
                  f"bench {r['bench_s']:7.1f} s ({t_serial / r['bench_s']:.2f}x serial)  load {load()}")
    for name, r in results.items():
        print(f"{name} rows equal to serial: {r['rows'] == serial_rows}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
