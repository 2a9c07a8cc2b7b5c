"""spawn_cluster.py --speedup auto: the paces it tries and what it says; the flights are stood in for (each
attempt's flight is the slow tests' business), so this is fast."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
THREE = REPO / "tests" / "e2e" / "configs" / "three_short.yaml"
sys.path.insert(0, str(REPO / "tools"))

import spawn_cluster  # noqa: E402


def _fake_attempts(monkeypatch, codes: list[int]) -> list[float]:
    paces: list[float] = []
    results = iter(codes)

    def attempt(args, sc, gcs_addrs, netplan):
        paces.append(args.speedup)
        return next(results)

    monkeypatch.setattr(spawn_cluster, "_attempt", attempt)
    return paces


@pytest.mark.parametrize(("codes", "want_paces", "want_code", "said"), [
    ([0], [1.0], 0, "1x exit 0; the result above is the run at 1x"),
    ([3, 0], [1.0, 0.5], 0, "1x not real time; 0.5x exit 0; the result above is the run at 0.5x"),
    ([3, 1], [1.0, 0.5], 1, "0.5x exit 1; the result above is the run at 0.5x"),     # a FAIL is not retried
    ([3, 3, 3], [1.0, 0.5, 0.25], 3, "0.25x not real time; not real time at any pace"),
    ([130], [1.0], 130, "1x exit 130"),                                                # interrupted: stop
])
def test_auto_flies_slower_only_while_not_real_time(monkeypatch, capsys, codes, want_paces, want_code, said):
    paces = _fake_attempts(monkeypatch, codes)
    assert spawn_cluster.main(["--scenario", str(THREE), "--speedup", "auto", "--gcs-out", "none"]) == want_code
    assert paces == want_paces
    out = capsys.readouterr().out
    assert said in out
    assert out.count("flying it again at") == len(want_paces) - 1


def test_a_number_flies_once_at_that_pace(monkeypatch, capsys):
    paces = _fake_attempts(monkeypatch, [3])
    assert spawn_cluster.main(["--scenario", str(THREE), "--speedup", "0.5", "--gcs-out", "none"]) == 3
    assert paces == [0.5] and "--speedup auto" not in capsys.readouterr().out


@pytest.mark.parametrize("bad", ["0", "-1", "nan", "inf", "fast", ""])
def test_a_bad_speedup_is_refused_with_the_fix(capsys, bad):
    with pytest.raises(SystemExit) as e:
        spawn_cluster.parse_args(["--speedup", bad])
    assert e.value.code == 2
    assert "give a positive number of simulated s per real s, or auto" in capsys.readouterr().err
