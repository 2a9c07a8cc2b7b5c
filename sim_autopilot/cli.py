"""Command line: ``sim-autopilot`` / ``python -m sim_autopilot`` (options in docs/emulator.md)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys

from apf_guidance.node.signing import SigningKeyError

from . import flavours
from .config import EmulatorConfig, EmulatorConfigError, build_config


def _sysid_list(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected sysids separated by commas, e.g. 1,2 (got {text!r})") from None
    if not ids or any(not 1 <= s <= 255 for s in ids):
        raise argparse.ArgumentTypeError(f"sysids are 1..255 (got {text!r})")
    return ids


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    d = EmulatorConfig()
    p = argparse.ArgumentParser(prog="sim-autopilot", description=(
        "MAVLink autopilot emulator: N double-integrator vehicles, each on its own UDP socket. Vehicle S sends to "
        "127.0.0.1:(BASE+S) (its guidance node) and to 127.0.0.1:BASE (the ground station) and obeys both."))
    src = p.add_mutually_exclusive_group()
    src.add_argument("--n", type=int, help="number of vehicles on a grid, sysids 1..N (default 1)")
    src.add_argument("--scenario", help="scenario YAML (the offline simulator's); its 'emulator:' section sets defaults")
    p.add_argument("--flavor", choices=flavours.names(), help=f"autopilot behaviour (default {d.flavor})")
    p.add_argument("--base-port", type=int, help=f"guidance of sysid S at BASE+S, GCS at BASE (default {d.base_port})")
    p.add_argument("--gcs-port", type=int, help="ground-station port (default: BASE)")
    p.add_argument("--vehicle-port-base", type=int,
                   help="vehicle S binds 127.0.0.1:(this+S); 0: ephemeral ports (default BASE+1000)")
    p.add_argument("--speedup", type=float, help="simulated seconds per real second (default 1)")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds (default: run until killed)")
    p.add_argument("--response", choices=["airframe", "exact"],
                   help="airframe: jerk/lean limits and lag of the flavour's stock firmware; exact: ideal double "
                        f"integrator capped at v_max (default {d.response})")
    p.add_argument("--streams", choices=["firmware", "all"],
                   help="firmware: the flavour's stock stream rates (ArduCopter sends only HEARTBEAT until asked); "
                        f"all: every link streams unasked (default {d.streams})")
    p.add_argument("--origins", choices=["shared", "per-vehicle"], help="EKF origins (default shared)")
    p.add_argument("--lpn-rate", dest="lpn_rate_hz", type=float, help=f"LOCAL_POSITION_NED Hz (default {d.lpn_rate_hz:g})")
    p.add_argument("--gpi-rate", dest="gpi_rate_hz", type=float, help=f"own GLOBAL_POSITION_INT Hz (default {d.gpi_rate_hz:g})")
    p.add_argument("--relay-rate", dest="relay_rate_hz", type=float,
                   help=f"neighbours' GLOBAL_POSITION_INT relay Hz, 0 off (default {d.relay_rate_hz:g})")
    p.add_argument("--relay-range", dest="relay_range_m", type=float, help="radio range in m (default unlimited)")
    p.add_argument("--no-relay-batch", dest="relay_batch", action="store_const", const=False,
                   help="one relayed message per datagram instead of packing up to 1400 bytes")
    p.add_argument("--relay-listeners", dest="relay_listeners", type=_sysid_list, metavar="S,S,...",
                   help="only these vehicles' guidance links hear the relay (default: every vehicle's)")
    p.add_argument("--threat-rate", dest="threat_rate_hz", type=float, help="ADSB_VEHICLE Hz per threat (default 5)")
    p.add_argument("--a-max", dest="a_max_mps2", type=float, help="vehicle acceleration limit (default: scenario)")
    p.add_argument("--v-max", dest="v_max_mps", type=float, help="vehicle speed limit (default: scenario)")
    p.add_argument("--noise", dest="noise_sigma_m", type=float, help="positioning noise sigma in m (default 0)")
    p.add_argument("--wind", dest="wind_accel_ned_mps2", type=float, nargs=3, metavar=("N", "E", "D"),
                   help="steady disturbance acceleration, m/s^2 NED")
    p.add_argument("--gust", dest="gust_sigma_mps2", type=float, help="white disturbance sigma, m/s^2")
    p.add_argument("--latency-ms", type=float, help="link latency, simulated ms (both directions)")
    p.add_argument("--jitter-ms", type=float, help="extra uniform random latency, simulated ms")
    p.add_argument("--loss", type=float, help="datagram loss probability 0..1 (both directions)")
    p.add_argument("--failsafe", dest="failsafe_action", choices=["hold", "land"],
                   help="PX4 offboard-loss action (COM_OBL_RC_ACT; default hold)")
    p.add_argument("--accept-any-source", action="store_const", const=True,
                   help="also obey datagrams from addresses other than BASE+S and the GCS port")
    p.add_argument("--signing-key", dest="signing_key_file", help="MAVLink 2 signing key file (32 bytes, 64 hex, or passphrase)")
    p.add_argument("--log", dest="log_path", help="ground-truth MCAP log file")
    p.add_argument("--stats-interval", dest="stats_interval_s", type=float, help="simulated s between stats lines (0 off)")
    p.add_argument("--stats-file", metavar="PATH",
                   help="rewrite PATH (atomically) with a JSON object of real-time lag, setpoint ages and what was "
                        "superseded, expired or deduplicated, every status period and at exit (docs/emulator.md)")
    p.add_argument("--seed", type=int, help="random seed (noise, loss, jitter)")
    p.add_argument("-v", "--verbose", action="store_true", help="log every mode/arming event")
    return p.parse_args(argv)


_NOT_CONFIG = {"n", "scenario", "duration", "verbose", "stats_file"}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(message)s")
    scenario = None
    try:
        section, source = {}, "<command line>"
        if args.scenario:
            from apf_guidance.scenario import ScenarioError, load_scenario

            try:
                scenario = load_scenario(args.scenario)
            except ScenarioError as err:
                print(err, file=sys.stderr)
                return 2
            section, source = scenario.emulator, args.scenario
        cfg = build_config(section, {k: v for k, v in vars(args).items() if k not in _NOT_CONFIG}, source)
    except EmulatorConfigError as err:
        print(err, file=sys.stderr)
        return 2
    if args.n is not None and not 1 <= args.n <= 250:
        print("--n: between 1 and 250 vehicles", file=sys.stderr)
        return 2
    try:
        return asyncio.run(run_emulator(cfg, scenario, args.n, args.duration, install_signals=True,
                                        stats_file=args.stats_file))
    except KeyboardInterrupt:
        return 0
    except SigningKeyError as err:      # --signing-key: one line naming the file (the node's loader)
        print(f"sim-autopilot: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"sim-autopilot: cannot open sockets: {err}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL)


async def run_emulator(cfg: EmulatorConfig, scenario, n: int | None, duration_s: float | None,
                       install_signals: bool = False, stats_file: str | None = None) -> int:
    """Build, announce, run and summarise one emulator; returns the exit status."""
    import contextlib

    from .emulator import Emulator

    emu = Emulator(cfg, scenario, n)
    emu.stats_file = stats_file
    if install_signals:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError):
                loop.add_signal_handler(sig, emu.stop)
    writer = None
    if cfg.log_path:
        writer = open_truth_log(cfg, emu)
    try:
        task = asyncio.create_task(emu.run(duration_s))
        while not emu.ready.is_set() and not task.done():
            await asyncio.sleep(0.01)
        if not task.done():
            ports = emu.ports()
            first = emu.vehicles[0].sysid
            print(f"sim_autopilot: {emu.n} {cfg.flavor} vehicle(s), speedup {cfg.speedup:g}; vehicle S sends to "
                  f"127.0.0.1:{cfg.base_port}+S and to GCS 127.0.0.1:{cfg.gcs}; sysid {first} bound to "
                  f"127.0.0.1:{ports.get(first)}", file=sys.stderr, flush=True)
        await task
    finally:
        if writer is not None:
            for inc in emu.truth.incidents:
                writer.event(inc.t_s, inc.sysid, "incident", inc.text())
            writer.__exit__(None, None, None)
    print(emu.stats_line(), file=sys.stderr)
    rep = emu.stats_report()
    print(f"sim_autopilot {'real time' if rep['real_time'] else 'NOT real time'}: physics lag max "
          f"{rep['lag_max_s']:.3f} sim-s, beyond {rep['lag_bound_s']:.3f} s for "
          f"{100 * rep['lag_over_bound_frac']:.1f} % of {rep['wall_s']:.1f} s wall; setpoints superseded "
          f"{rep['setpoints_superseded']}, expired {rep['setpoints_expired']}; commands deduplicated "
          f"{rep['commands_deduplicated']}", file=sys.stderr)
    print(emu.truth.summary(), file=sys.stderr)
    for inc in emu.truth.incidents:
        print("  " + inc.text(), file=sys.stderr)
    return 0


def open_truth_log(cfg: EmulatorConfig, emu):
    """The ground-truth MCAP writer (apf_guidance.logging_mcap), or None with a warning if unavailable."""
    try:
        from apf_guidance.logging_mcap import RunLogWriter
    except ImportError as err:
        print(f"sim-autopilot: --log needs apf_guidance.logging_mcap ({err}); not logging", file=sys.stderr)
        return None
    meta = {"flavor": cfg.flavor, "speedup": str(cfg.speedup), "origins": cfg.origins,
            "sysids": ",".join(str(v.sysid) for v in emu.vehicles), "config": cfg.model_dump_json()}
    writer = RunLogWriter(cfg.log_path, source="emulator", metadata=meta)
    writer.__enter__()
    if emu.scenario is not None:
        writer.scenario(emu.scenario)
    emu.writer = writer
    return writer
