#!/usr/bin/env python3
"""What MAVLink 2 signing costs the node per message: CPU time (time.process_time) to encode and pack one
SET_POSITION_TARGET_LOCAL_NED and to parse one LOCAL_POSITION_NED, unsigned and signed (SHA-256, the clock
check), side by side in one run; medians of 7 runs of 20,000 messages each and the signed/unsigned ratios.

    python3 tools/bench_signing.py
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from apf_guidance.node.link import make_mav  # noqa: E402
from apf_guidance.node.protocol import Encoder  # noqa: E402
from apf_guidance.node.signing import LinkSigning  # noqa: E402

KEY = bytes(range(1, 33))
N, RUNS = 20_000, 7


def one_run() -> dict[tuple[str, bool], float]:
    out = {}
    for signed in (False, True):
        mav = make_mav(1, 191)
        sig = LinkSigning(KEY) if signed else None
        if sig is not None:
            sig.attach(mav)
        enc = Encoder(mav, 1)
        t = time.process_time()
        for i in range(N):
            if sig is not None:
                sig.before_send()
            enc.setpoint(i * 0.02, "velocity", (1.0, 0.5, 0.0), None).pack(mav)
        out[("tx", signed)] = (time.process_time() - t) / N * 1e6
        ap, rx = make_mav(1, 1), make_mav(1, 191)
        if signed:
            LinkSigning(KEY).attach(ap)
            LinkSigning(KEY).attach(rx)
        frames = [ap.local_position_ned_encode(i, 1.0, 2.0, -3.0, 0, 0, 0).pack(ap) for i in range(N)]
        t = time.process_time()
        for f in frames:
            rx.parse_buffer(f)
        out[("rx", signed)] = (time.process_time() - t) / N * 1e6
    return out


def main() -> int:
    runs = [one_run() for _ in range(RUNS)]
    for way, what in (("tx", "encode + pack a setpoint"), ("rx", "parse LOCAL_POSITION_NED")):
        plain = statistics.median(r[(way, False)] for r in runs)
        signed = statistics.median(r[(way, True)] for r in runs)
        ratio = statistics.median(r[(way, True)] / r[(way, False)] for r in runs)
        print(f"{what:26s} unsigned {plain:6.2f} us  signed {signed:6.2f} us  ratio {ratio:4.2f} "
              f"(CPU time per message, median of {RUNS} x {N})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
