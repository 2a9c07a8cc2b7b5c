"""The loop statistics: ring buffer percentiles and the parseable stats line."""

import numpy as np

from apf_guidance.node.stats import Samples, TickStats


def test_samples_keep_the_last_values():
    s = Samples(4)
    for x in range(6):
        s.append(float(x))
    assert len(s) == 4 and sorted(s.values().tolist()) == [2.0, 3.0, 4.0, 5.0]


def test_summary_and_line():
    st = TickStats(keep=100)
    for k in range(100):
        st.latency_s.append(1e-3 * (k + 1))
        st.compute_s.append(1e-4)
    st.ticks, st.setpoints, st.superseded, st.stale_refused = 100, 98, 19, 2
    s = st.summary()
    assert s["latency_p50_us"] == np.percentile(np.arange(1, 101) * 1e3, 50)
    assert (s["superseded"], s["stale_refused"]) == (19, 2)
    line = st.line(3)
    assert line.startswith("node 3 stats ticks=100 setpoints=98 superseded=19 stale_refused=2 latency_p50_us=")
    assert " safety_infeasible=0 " in line
    fields = dict(kv.split("=") for kv in line.split()[3:])
    assert int(fields["compute_p99_us"]) == 100
    assert (fields["neighbours_stale"], fields["stale_holds"], fields["hold_stale_s"]) == ("0", "0", "0.0")
    st.neighbours_stale, st.stale_holds, st.hold_stale_s = 1, 2, 5.26
    assert st.line(3).endswith(" neighbours_stale=1 stale_holds=2 hold_stale_s=5.3")


def test_percentiles_are_numpys_linear_interpolation():
    from apf_guidance.node.stats import percentiles

    rng = np.random.default_rng(7)
    for n in (1, 2, 3, 10, 101, 4096):
        a = rng.exponential(size=n)
        got = percentiles(a, (0.0, 50.0, 99.0, 100.0))
        assert np.allclose(got, np.percentile(a, (0, 50, 99, 100)), rtol=0, atol=1e-12), n
