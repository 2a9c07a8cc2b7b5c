"""The sweep runner (apf_guidance/sweep.py) with the randomised benchmark's real jobs: serial and a Dask
cluster of two worker processes give equal tables, an interrupted sweep resumes without redoing finished
jobs, and a worker killed mid-task loses no job. One LocalCluster for the whole module."""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import pytest
from dask.distributed import Client, Event, LocalCluster, Queue

from apf_guidance import sweep

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))
import bench_random  # noqa: E402

SCENARIOS = 4          # x 3 variants = 12 jobs, every family once
HORIZON_S = 2.0        # short roll-outs: the runner is under test, not the benchmark


@pytest.fixture(scope="module")
def cluster():
    """Two single-threaded worker processes on 127.0.0.1, shared by every test of this module."""
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as c:
        yield c


@pytest.fixture(scope="module")
def remote(cluster) -> sweep.ExecutorSpec:
    """The cluster as a tool's --scheduler sees it: by address."""
    return sweep.ExecutorSpec("remote", 2, cluster.scheduler_address)


@pytest.fixture(scope="module")
def jobs() -> list[tuple]:
    return bench_random.make_jobs(seed=3, count=SCENARIOS, duration_s=HORIZON_S)


@pytest.fixture(scope="module")
def serial_rows(jobs) -> list[dict]:
    return sweep.run_sweep(bench_random.run_one, jobs, sweep.ExecutorSpec("serial")).rows


def test_cluster_and_serial_give_equal_tables(jobs, serial_rows, remote):
    out = sweep.run_sweep(bench_random.run_one, jobs, remote, by_value=[bench_random])
    assert out.computed == len(jobs) and out.reused == 0
    assert out.rows == serial_rows                       # every field, bit for bit, in job order
    assert bench_random.table(out.rows) == bench_random.table(serial_rows)
    assert [(r["index"], r["variant"]) for r in out.rows] == [(j[1], j[2]) for j in jobs]
    assert {r["family"] for r in out.rows} == set(bench_random.FAMILIES)


class Interrupted(Exception):
    pass


def test_interrupted_sweep_resumes_computing_only_the_rest(tmp_path, jobs, serial_rows, remote):
    path = tmp_path / "results.jsonl"
    first: list[tuple] = []

    def stop_after_five(job, row):
        first.append(tuple(job))
        if len(first) == 5:
            raise Interrupted

    with pytest.raises(Interrupted), sweep.Sweep(remote, [bench_random]) as s:
        s.run(bench_random.run_one, jobs, path, on_result=stop_after_five)
    lines = path.read_text().splitlines()
    assert len(lines) == 5                               # each result written the moment it arrived
    assert {tuple(json.loads(line)["row"][k] for k in ("index", "variant")) for line in lines} == \
        {(j[1], j[2]) for j in first}

    second: list[tuple] = []
    with sweep.Sweep(remote, [bench_random]) as s:
        out = s.run(bench_random.run_one, jobs, path, on_result=lambda job, row: second.append(tuple(job)))
    assert (out.reused, out.computed) == (5, len(jobs) - 5)
    assert sorted(second) == sorted(set(map(tuple, jobs)) - set(first))   # only the rest
    assert out.rows == serial_rows
    assert bench_random.table(out.rows) == bench_random.table(serial_rows)
    assert len(path.read_text().splitlines()) == len(jobs)

    again = sweep.run_sweep(bench_random.run_one, jobs, sweep.ExecutorSpec("serial"), path)
    assert (again.reused, again.computed, again.rows) == (len(jobs), 0, serial_rows)


def test_a_line_cut_short_is_dropped_and_recomputed(tmp_path, jobs, serial_rows):
    path = tmp_path / "results.jsonl"
    sweep.run_sweep(bench_random.run_one, jobs[:3], sweep.ExecutorSpec("serial"), path)
    whole = path.read_bytes()
    path.write_bytes(whole[: whole.rindex(b"\n", 0, len(whole) - 1) + 1] + whole.splitlines()[-1][:25])
    assert len(sweep.read_results(path)) == 2
    assert path.read_bytes().endswith(b"\n")             # the fragment is gone, appends start clean
    out = sweep.run_sweep(bench_random.run_one, jobs[:4], sweep.ExecutorSpec("serial"), path)
    assert (out.reused, out.computed, out.rows) == (2, 2, serial_rows[:4])


def test_rows_are_json_builtins_and_keys_name_the_job():
    import numpy as np

    row = sweep.normalise_row({"ok": np.bool_(True), "n": np.int64(3), "x": np.float64(0.1),
                               "inf": float("inf"), "v": np.array([1.5, 2.0])})
    assert row == {"ok": True, "n": 3, "x": 0.1, "inf": float("inf"), "v": [1.5, 2.0]}
    assert type(row["ok"]) is bool and type(row["n"]) is int
    assert sweep.job_key(bench_random.run_one, (1, 2, "improved", False, None)) == \
        sweep.job_key(bench_random.run_one, [1, 2, "improved", False, None])
    assert sweep.job_key(bench_random.run_one, (1, 2, "improved", False, None)) != \
        sweep.job_key(bench_random.run_one, (1, 2, "gaussian", False, None))


VICTIM = -1


def victim_or_square(job: tuple[int, str]) -> dict:
    """Job VICTIM, on its first attempt (no marker file yet), tells the test its process id and blocks until
    it is killed; every other job (and the retried victim) returns its square."""
    k, marker = job
    if k == VICTIM:
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pass                                         # a retry: the first attempt's worker was killed
        else:
            os.close(fd)
            Queue("victim").put(os.getpid())
            Event("never-set").wait(60)                  # only SIGKILL ends this attempt in time
            return {"job": k, "square": None}
    return {"job": k, "square": k * k}


def test_a_worker_killed_mid_task_loses_no_job(tmp_path, cluster):
    killed: list[int] = []

    def kill_the_victim_first(job, row):
        if not killed:
            with Client(cluster) as c:
                pid = Queue("victim", client=c).get(timeout=60)
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    spec = sweep.ExecutorSpec("remote", 2, cluster.scheduler_address)
    marker = str(tmp_path / "victim-started")
    jobs = [(k, marker) for k in (VICTIM, *range(20))]
    t0 = time.monotonic()
    with sweep.Sweep(spec, [sys.modules[__name__]]) as s:
        out = s.run(victim_or_square, jobs, tmp_path / "r.jsonl", on_result=kill_the_victim_first)
    assert killed and time.monotonic() - t0 < 50        # the victim's first attempt did not finish
    assert out.rows == [{"job": k, "square": k * k} for k, _ in jobs]
    assert out.computed == len(jobs)
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)
    with Client(cluster) as client:
        client.wait_for_workers(2, timeout=60)           # the nanny restarted the killed worker


def test_tool_cli_serial_writes_and_resumes(tmp_path, capsys):
    path = tmp_path / "bench.jsonl"
    args = ["--serial", "--seed", "3", "--count", "1", "--duration-s", str(HORIZON_S), "--results", str(path)]
    assert bench_random.main(args) == 0
    first = capsys.readouterr().out
    assert "3 jobs (3 computed)" in first and "serial" in first
    assert bench_random.main(args) == 0
    second = capsys.readouterr().out
    assert "3 jobs (0 computed, 3 read back from the results file)" in second
    assert first.split("\n", 1)[1] == second.split("\n", 1)[1]     # the same table


def half(job: int) -> dict:
    return {"job": job, "half": job / 2}


def test_ctrl_c_keeps_the_rows_and_says_how_to_resume(tmp_path):
    path = tmp_path / "r.jsonl"

    def ctrl_c_at_three(job, row):
        if job == 2:
            raise KeyboardInterrupt

    with pytest.raises(SystemExit, match=r"interrupted after 3 new results; 3 results are in .*r\.jsonl: rerun"):
        sweep.Sweep(sweep.ExecutorSpec("serial")).run(half, list(range(6)), path, on_result=ctrl_c_at_three)
    out = sweep.run_sweep(half, list(range(6)), sweep.ExecutorSpec("serial"), path)
    assert (out.reused, out.computed) == (3, 3)
    assert out.rows == [{"job": k, "half": k / 2} for k in range(6)]
