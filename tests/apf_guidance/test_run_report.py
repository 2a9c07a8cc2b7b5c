"""The cluster summary's words: no inf/NaN stand-ins, a compact table at large N, the real-time verdict
from the emulator's stats and the exit status of each outcome."""

from __future__ import annotations

import math
import signal

import pytest

from apf_guidance import run_report as rr
from apf_guidance.metrics import RunSummary, VehicleSummary

REAL_TIME = {"t_sim_s": 120.0, "wall_s": 121.0, "lag_max_s": 0.03, "lag_bound_s": 0.04, "lag_over_bound_frac": 0.0,
             "setpoint_age_ms_p50": 5.0, "setpoint_age_ms_p99": 15.0, "setpoints_superseded": 12,
             "setpoints_expired": 0, "commands_deduplicated": 3, "real_time": True}
BEHIND = {**REAL_TIME, "lag_max_s": 74.56, "lag_over_bound_frac": 0.93, "setpoint_age_ms_p50": 9130.0,
          "real_time": False}


def _vehicle(sysid: int, arrived: float | None = 30.0, err: float = 0.1, sep: float = 2.5, collided: bool = False,
             obs: float = math.inf, thr: float = math.inf) -> VehicleSummary:
    return VehicleSummary(sysid, arrived, err, sep, obs, thr, 1.0, 2.0, 0.0, collided)


def _summary(vs: list[VehicleSummary]) -> RunSummary:
    return RunSummary(tuple(vs), sum(v.collided for v in vs) // 2, 0, 0, False, False, 0.5, 2.0)


def test_a_real_time_run_reports_its_lag_and_keeps_its_result():
    rt = rr.realtime_verdict(REAL_TIME, speedup=1.0)
    assert rt.known and rt.real_time and rt.advice is None
    assert "max 0.03 s behind real time (bound 0.04 s" in rt.line and "p99 15 ms" in rt.line
    assert rr.verdict(True, rt, None) == ("OK", 0)
    assert rr.verdict(False, rt, None) == ("FAIL", 1)


@pytest.mark.parametrize(("speedup", "suggested"), [(1.0, "0.5"), (2.0, "1"), (0.5, "0.25")])
def test_a_run_that_fell_behind_gets_its_own_status_and_the_fix(speedup, suggested):
    rt = rr.realtime_verdict(BEHIND, speedup=speedup)
    assert rt.known and not rt.real_time
    assert rt.advice == (f"not real time: the emulator fell up to 74.6 s behind; rerun with --speedup {suggested} "
                         "or fewer vehicles")
    # the collisions and late arrivals of such a run are the pace's, not the algorithm's
    assert rr.verdict(False, rt, None) == ("NOT REAL TIME", rr.EXIT_NOT_REAL_TIME)
    assert rr.verdict(True, rt, None) == ("NOT REAL TIME", 3)


@pytest.mark.parametrize("stats", [None, [1, 2], "garbage", {"real_time": True}, {**REAL_TIME, "real_time": "no"},
                                   {**REAL_TIME, "lag_max_s": "far"}, {**REAL_TIME, "wall_s": None}])
def test_missing_or_bad_stats_never_crash_and_blame_nobody(stats):
    rt = rr.realtime_verdict(stats, speedup=1.0)
    assert not rt.known and rt.real_time and rt.advice is None
    assert rt.line.startswith("emulator lag: ")
    assert rr.verdict(True, rt, None) == ("OK", 0)


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_an_interrupted_run_says_so_whatever_it_flew(sig, code):
    assert rr.verdict(False, rr.realtime_verdict(BEHIND, 1.0), sig) == (f"interrupted ({sig.name})", code)


def test_no_inf_or_nan_reaches_the_table():
    s = _summary([_vehicle(1, err=math.nan), _vehicle(2, arrived=None, sep=math.inf)])
    text = rr.vehicle_table(s) + rr.totals_line(s)
    assert "inf" not in text and "nan" not in text.lower().replace("n/a", "")
    row1, row2 = text.splitlines()[1:3]
    assert row1.split()[2] == "n/a" and row1.split()[4] == "none" and row1.split()[5] == "none"
    assert row2.split()[1] == "-" and row2.split()[3] == "none"
    lone = _summary([_vehicle(7, sep=math.inf)])
    assert "min uav-uav none (one UAV)" in rr.totals_line(lone)


def test_a_hundred_vehicles_get_totals_and_the_worst_rows():
    vs = [_vehicle(i, sep=2.0 + i / 100) for i in range(1, 101)]
    vs[41] = _vehicle(42, arrived=None, err=7.5)
    vs[76] = _vehicle(77, sep=0.3, collided=True)
    vs[77] = _vehicle(78, sep=0.3, collided=True)
    text = rr.vehicle_table(_summary(vs))
    lines = text.splitlines()
    assert len(lines) < 20
    assert lines[0].startswith("100 UAVs")
    assert any(ln.strip().startswith("final_err_m") and "max    7.50" in ln for ln in lines)
    rows = lines[lines.index(rr.HEAD) + 1:]
    assert [int(r.split()[0]) for r in rows] == [77, 78, 42, 1, 2]


def test_without_a_stats_file_the_status_line_gives_the_largest_lag():
    behind = ("sim_autopilot t=110.9s vehicles=9 rx_msgs=9409 tx_datagrams=133319 setpoint_age_ms p50=5065 "
              "p99=9900 max=9990 lag_max_ms=26595 dropped: none")
    rt = rr.realtime_from_status_line(behind, speedup=1.0)
    assert rt.known and not rt.real_time
    assert rt.advice == "not real time: the emulator fell up to 26.6 s behind; rerun with --speedup 0.5 or fewer vehicles"
    assert "p50 5065 ms, p99 9900 ms" in rt.line
    fine = "sim_autopilot t=20.0s vehicles=3 rx_msgs=989 setpoint_age_ms p50=0 p99=10 max=10 lag_max_ms=25 dropped: none"
    assert rr.realtime_from_status_line(fine, 1.0).real_time
    nodes_behind = "sim_autopilot t=110s setpoint_age_ms p50=3150 p99=9755 max=9990 lag_max_ms=840 dropped: none"
    rt = rr.realtime_from_status_line(nodes_behind, 2.0)
    assert not rt.real_time and rt.advice == ("not real time: half the setpoints reached the vehicles more than "
                                              "3.1 s late (the nodes fell behind); rerun with --speedup 1 or fewer "
                                              "vehicles")
    assert rr.realtime_from_status_line("sim_autopilot t=0.2s vehicles=3 dropped: none", 1.0) is None
    assert rr.realtime_from_status_line(None, 1.0) is None
    assert rr.realtime_from_status_line("lag_max_ms=oops", 1.0) is None


def test_node_stats_lines_parse_and_other_lines_do_not():
    line = ("2026-12-21 12:00:00 WARNING node 3 stats ticks=1500 setpoints=1490 superseded=4 stale_refused=10 "
            "latency_p50_us=900 latency_p99_us=4100 compute_p50_us=700 compute_p99_us=1200 safety_infeasible=0")
    sysid, nums = rr.parse_node_stats(line)
    assert sysid == 3 and nums["ticks"] == 1500 and nums["stale_refused"] == 10 and nums["latency_p99_us"] == 4100
    for other in ("node x stats ticks=1", "sim_autopilot t=3 stats", "", "node 3 ticks=5", "node 4 stats ticks=abc"):
        got = rr.parse_node_stats(other)
        assert got is None or got[1] == {}


def test_nodes_that_refused_stale_states_make_the_run_not_real_time():
    fine = {1: {"ticks": 1000, "stale_refused": 10}, 2: {"ticks": 1000, "stale_refused": 0, "latency_p99_us": 5000}}
    rt = rr.nodes_verdict(fine, 1.0)
    assert rt.real_time and "10 of 2000 ticks" in rt.line and "5.0 ms" in rt.line
    behind = {**fine, 7: {"ticks": 1000, "stale_refused": 30}}
    rt = rr.nodes_verdict(behind, 1.0)
    assert not rt.real_time and "7 (3.0 %)" in rt.advice and "--speedup 0.5" in rt.advice
    word, code = rr.verdict(True, rr.combined(rr.realtime_verdict(None, 1.0), rt), None)
    assert (word, code) == ("NOT REAL TIME", rr.EXIT_NOT_REAL_TIME)


def test_no_node_stats_blames_nobody():
    rt = rr.nodes_verdict({}, 1.0)
    assert rt.real_time and not rt.known and "not reported" in rt.line
    emu = rr.realtime_verdict(None, 1.0)
    assert rr.combined(emu, rt).real_time
