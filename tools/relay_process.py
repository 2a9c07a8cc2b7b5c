"""What the vehicle network's relay processes (mavlink_router.py, mesh_radio.py, serial_link.py) share: their
counters written atomically as JSON, and running until SIGINT, SIGTERM or SIGHUP with one final line."""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable
from pathlib import Path

from sim_autopilot.realtime import write_json_atomic as write_json  # noqa: F401  (the project's atomic writer)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def serve(name: str, relay, stats_file: Path | None, banner: str, final: Callable[[], str]) -> int:
    """Run ``relay.run(stop, stats_file)`` until a stop signal, then ``relay.close()`` and print ``final()``;
    ``banner`` is printed once the signals are caught (so a stop right after it is a clean one)."""
    stopping: list[int] = []
    for sig in STOP_SIGNALS:
        signal.signal(sig, lambda s, _f: stopping.append(s))
    print(f"{name}: {banner}", file=sys.stderr, flush=True)
    try:
        relay.run(lambda: bool(stopping), stats_file)
    finally:
        relay.close()
        print(f"{name}: {final()}", file=sys.stderr, flush=True)
    return 0
