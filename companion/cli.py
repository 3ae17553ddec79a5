"""``companion`` command line: ``demo`` (simulated vehicle) and ``run`` (the vehicle)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import tempfile

from companion import __version__, argtypes
from companion.config import (
    _RANGES,
    DEFAULT_CONFIG_PATH,
    Config,
    ConfigError,
    GpsConfig,
    ImuConfig,
    LiveConfig,
    LogConfig,
    MavlinkConfig,
    SimConfig,
    check_devices,
    check_signing_key,
    imu_rate_problem,
    load_config,
)
from drivers.errors import DriverError

EXIT_CONFIG = 2  # bad configuration or missing device: do not restart in a loop
EXIT_RUNTIME = 1
EXIT_RESTART = 75  # a MAVLink restart command (mavlink_bridge.commands): systemd restarts us


def _parse_baud(text: str) -> int:
    try:
        baud = int(text)
    except ValueError:
        baud = -1
    if baud != 0 and not 1200 <= baud <= 921600:
        raise argparse.ArgumentTypeError(
            f"expected a baud rate in [1200, 921600] or 0 (detect), got {text!r}")
    return baud


def _config_range(key: str, unit: str = ""):
    """The type function of a flag that sets config key ``key``: the config's range."""
    from companion.config import _RANGES

    lo, hi = _RANGES[key]
    return argtypes.number(lo, hi, unit=unit)


def _config_int(key: str):
    """As ``_config_range``, for an integer key."""
    from companion.config import _RANGES

    lo, hi = _RANGES[key]
    return argtypes.number(lo, hi, integer=True)


def _imu_rate(text: str) -> float:
    def divider(rate: float) -> None:
        problem = imu_rate_problem(rate, ImuConfig().dlpf_cfg)
        if problem is not None:
            raise argparse.ArgumentTypeError(problem)

    lo, hi = _RANGES["imu.sample_rate_hz"]
    return argtypes.number(lo, hi, unit="Hz", extra=divider)(text)


def _endpoint(text: str) -> str:
    from mavlink_bridge.config import parse_endpoint_url

    try:
        parse_endpoint_url(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _fault(text: str):
    from drivers.sim.faults import parse_fault

    try:
        return parse_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# options whose value may start with '-' (argtypes.join_negative_values)
_VALUE_OPTIONS = ("--origin", "--duration", "--imu-rate", "--gps-rate", "--gps-baud", "--seed",
                  "--latitude", "--altitude", "--pose-seconds", "--sim-shake")


# the self-contained commands: name -> the module whose ``add_parser`` registers it. Only
# the invoked one is imported (``_build_parser``): ``companion run`` loads nothing that only
# review, calibration, replay or the log tools use (issue 16, tests/test_imports_lean.py).
_TOOL_COMMANDS = {
    "calibrate": "companion.calibrate",
    "gps-decode": "companion.gps_decode",
    "log": "companion.logtools",
    "review": "companion.review",
    "replay": "companion.replay",
}
_ALL_COMMANDS = ("demo", "run", *_TOOL_COMMANDS)


def _command_word(argv: list[str]) -> str | None:
    """The subcommand ``argv`` invokes, or None when every subcommand's parser is needed:
    no command, top-level help or version before it, or an unknown one (whose error lists
    the choices). The top-level options take no value: the first other word is the command."""
    for tok in argv:
        if tok in ("-h", "--help", "--version"):
            return None
        if not tok.startswith("-"):
            return tok if tok in _ALL_COMMANDS else None
    return None


def _build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``companion`` parser; with ``command`` (``_command_word``), only that
    subcommand's parser is built (and its module imported), which parses that command's
    arguments exactly as the whole parser does."""
    import importlib

    p = argtypes.OneLineParser(prog="companion", description="GPS/INS companion navigation daemon")
    p.add_argument("--version", action="version", version=f"companion {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)
    if command in (None, "demo"):
        _add_demo_parser(sub)
    if command in (None, "run"):
        _add_run_parser(sub)
    for name, module in _TOOL_COMMANDS.items():
        if command in (None, name):
            importlib.import_module(module).add_parser(sub)
    return p


def _add_demo_parser(sub) -> None:
    from drivers.sim.faults import DEFAULT_FAULT_DURATION_S, FAULT_KINDS

    d = sub.add_parser("demo", help="run the daemon on the simulated vehicle")
    d.add_argument("--duration", type=argtypes.seconds, default=60.0, metavar="S",
                   help="seconds to run (default 60)")
    d.add_argument("--scenario", default="tennis_court", help="tennis_court (default), car_drive, static")
    d.add_argument("--origin", type=argtypes.origin, default=None, metavar="LAT,LON,ALT_M",
                   help="start point of the simulated trajectory (default 37.5665,126.9780,30; "
                        "negative values as typed: --origin -33.86,151.21,20)")
    d.add_argument("--endpoint", action="append", default=None, type=_endpoint, metavar="URL",
                   help="pymavlink connection string, repeatable (default udpout:127.0.0.1:14550): "
                        "udpout:HOST:PORT, udpin:HOST:PORT, udp:HOST:PORT (listens, like udpin), "
                        "tcp:HOST:PORT, tcpin:HOST:PORT, /dev/DEVICE,BAUD")
    d.add_argument("--log-dir", default="./logs", help="where the MCAP log goes (default ./logs)")
    d.add_argument("--no-log", action="store_true", help="do not record an MCAP log")
    d.add_argument("--log-queue", type=_config_int("log.queue_max_records"), default=None,
                   metavar="RECORDS", help="records queued for the log's writer thread at most "
                   "(log.queue_max_records, default 8192); beyond, records are dropped and counted")
    d.add_argument("--live-port", type=_config_int("live.port"), default=0, metavar="PORT",
                   help="serve a Foxglove WebSocket live view on 127.0.0.1:PORT (0: off, the "
                        "default; needs the 'live' extra: pip install 'gps-ins-companion[live]')")
    d.add_argument("--seed", type=argtypes.seed, default=0, help="simulator random seed")
    d.add_argument("--profile", choices=("paper", "robust"), default="robust",
                   help="fusion profile (default robust)")
    d.add_argument("--wmm", action="store_true",
                   help="magnetic declination from the World Magnetic Model (simulated field and fusion)")
    d.add_argument("--imu-rate", type=_imu_rate, default=100.0, metavar="HZ",
                   help="IMU sample rate, 1000/(1+n) Hz in [4, 1000] (default 100)")
    d.add_argument("--gps-rate", type=_config_range("sim.gps_rate_hz", "Hz"), default=5.0, metavar="HZ",
                   help="simulated GPS rate in [1, 10] (default 5)")
    d.add_argument("--gps-baud", type=_parse_baud, default=115200, metavar="BAUD",
                   help="the daemon's gps.baudrate (default 115200; 0: detect on every open); the "
                        "simulated receiver runs at that rate (9600 when detected)")
    d.add_argument("--calibration", default=None, metavar="FILE",
                   help="installation calibration to apply (fusion.calibration_file), e.g. from "
                        "`companion calibrate imu --sim --out FILE` (same --seed: the same unit)")
    d.add_argument("--fault", action="append", default=[], type=_fault, metavar="KIND@START[+DUR][:UT]",
                   help="inject a fault into the simulated vehicle, repeatable, e.g. gps_unplug@12+3 "
                        "or mag_magnet@20+30:40 (a 40 uT magnet fixed to the body): "
                        f"from START s for DUR s (default {DEFAULT_FAULT_DURATION_S:g} s; bursts and "
                        f"test hooks are one-off) (kinds: {', '.join(FAULT_KINDS)})")


def _add_run_parser(sub) -> None:
    r = sub.add_parser("run", help="run the daemon on the devices named in a TOML config")
    r.add_argument("--config", default=str(DEFAULT_CONFIG_PATH), help=f"config file (default {DEFAULT_CONFIG_PATH})")
    r.add_argument("--duration", type=argtypes.seconds, default=None, metavar="S",
                   help="stop after S seconds")
    r.add_argument("--check", action="store_true",
                   help="open and probe everything the run would use (I2C bus and MPU-9150, GPS port "
                        "and its data, MAVLink endpoints, log directory, calibration file, signing "
                        "key), print a checklist, exit 2 on a failure")


def _demo_config(args) -> Config:
    base = Config()
    origin = args.origin if args.origin is not None else SimConfig().origin
    return dataclasses.replace(
        base,
        imu=dataclasses.replace(ImuConfig(), backend="sim", sample_rate_hz=args.imu_rate),
        gps=dataclasses.replace(GpsConfig(), backend="sim", baudrate=args.gps_baud),
        # the simulated receiver writes each epoch at its measurement instant: no latency
        fusion=dataclasses.replace(base.fusion, profile=args.profile, gps_latency_s=0.0,
                                   declination_source="wmm" if args.wmm else "configured",
                                   calibration_file=(args.calibration if args.calibration
                                                     is not None else base.fusion.calibration_file)),
        mavlink=dataclasses.replace(MavlinkConfig(), endpoints=args.endpoint or ["udpout:127.0.0.1:14550"]),
        log=LogConfig(enabled=not args.no_log, dir=args.log_dir,
                      **({} if args.log_queue is None else {"queue_max_records": args.log_queue})),
        live=dataclasses.replace(LiveConfig(), port=args.live_port),
        sim=SimConfig(scenario=args.scenario, origin=origin, seed=args.seed, gps_rate_hz=args.gps_rate),
    )


def _make_sim(cfg: Config, gps_link_path=None):
    from drivers.sim.gps_receiver import matching_baud
    from drivers.sim.vehicle import SimVehicle

    declination = cfg.fusion.declination_deg
    if cfg.fusion.declination_source == "wmm":  # the simulated earth field follows the model
        from datetime import datetime, timezone

        from fusion.declination import declination_deg

        lat, lon, alt = cfg.sim.origin
        declination = declination_deg(lat, lon, alt, datetime.now(timezone.utc))

    return SimVehicle(
        scenario=cfg.sim.scenario,
        origin=tuple(cfg.sim.origin),
        imu_rate_hz=cfg.imu.sample_rate_hz,
        gps_rate_hz=cfg.sim.gps_rate_hz,
        seed=cfg.sim.seed,
        mounting=cfg.imu.mounting,
        declination_deg=declination,
        gps_link_path=gps_link_path,
        gps_baud=matching_baud(cfg.gps.baudrate),  # the receiver's UART at the rate the daemon opens
    )


def _install_signals(daemon) -> None:
    def handler(signum, frame):
        daemon.stop()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGHUP, lambda signum, frame: daemon.request_reopen())  # logrotate-style


def _quiet_stdout() -> None:
    """stdout's reader went away (``| head``): later writes go nowhere, and the
    interpreter's final flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def _print_status(line: str) -> None:
    """A status line on stdout; a closed pipe stops the lines, never the daemon."""
    try:
        print(line, flush=True)
    except BrokenPipeError:
        _quiet_stdout()


def _print_summary(s) -> None:
    print("--- summary ---")
    print(f"ran {s.duration_s:.1f} s; navigator phase at end: {s.nav_phase}")
    print(f"samples: imu {s.imu_samples} ({s.imu_rejected} flagged saturated/stuck, not fused), "
          f"mag {s.mag_samples}, gps fixes {s.gps_fixes}, dropped {s.dropped_samples}"
          + (f"; log records dropped {s.log_dropped} (disk too slow)" if s.log_dropped else ""))
    if s.duration_s > 0:
        rates = ", ".join(f"{k} {v} ({v / s.duration_s:.1f} Hz)" for k, v in sorted(s.sent.items()))
        print(f"MAVLink sent: {rates or 'nothing (no endpoint reached)'}")
    for name, (reason, attempts) in s.endpoint_problems.items():
        print(f"MAVLink endpoint {name}: DOWN at the end: {reason} ({attempts} failed attempts)")
    if s.rms_pos_err_m is not None:
        print(f"error vs simulator truth: horizontal RMS {s.rms_pos_err_m:.2f} m, max {s.max_pos_err_m:.2f} m; "
              f"attitude max {s.max_att_err_deg:.2f} deg, RMS {s.rms_att_err_deg:.2f} deg")
    if s.log_path is not None and not s.log_path.exists():
        print(f"log: none written in {s.log_path.parent} (logging stopped: see the errors above)")
    elif s.log_path is not None:
        counts = ", ".join(f"{k} {v}" for k, v in sorted(s.log_counts.items()))
        print(f"log: {s.log_path} ({counts})")


def _check(cfg: Config, path: str, sim, overrides=None) -> int:
    """``run --check``: the checklist on stdout (``companion.preflight``: every item, each
    failure among them); the first failure also as the one ``config error`` line on stderr
    naming its key, as for a bad config; exit 2 on a failure."""
    from companion.preflight import FAIL, WARN, Preflight

    print(f"companion run --check {path}", flush=True)
    pf = Preflight(cfg, path, sim, on_item=lambda item: print(item.line(), flush=True),
                   overrides=overrides)
    try:
        items = pf.run()
    finally:
        if sim is not None:
            sim.stop()
    failed = [i for i in items if i.status == FAIL]
    warned = sum(1 for i in items if i.status == WARN)
    if failed:
        print(f"check: {len(failed)} failed, {warned} warning(s)", flush=True)
        print(f"companion: config error: {failed[0].key}: {failed[0].text}", file=sys.stderr)
        return EXIT_CONFIG
    print(f"check: OK ({warned} warning(s))" if warned else "check: OK", flush=True)
    return 0


def _run_daemon(cfg: Config, duration, sim=None, script=None, overrides=None) -> int:
    from companion.daemon import Daemon

    daemon = Daemon(cfg, sim_vehicle=sim, status_out=_print_status, overrides=overrides)
    if script is not None:
        script.nav_fault = daemon.inject_nav_fault
        script.disk_stall = daemon.inject_disk_stall
        script.start()
    _install_signals(daemon)
    summary = daemon.run(duration_s=duration)
    try:
        _print_summary(summary)
    except BrokenPipeError:
        _quiet_stdout()
    if summary.restart_requested:
        print(f"companion: restart requested over MAVLink: exit status {EXIT_RESTART} "
              "(systemd restarts the service)", file=sys.stderr)
        return EXIT_RESTART
    return 0


EXIT_BROKEN_PIPE = 128 + signal.SIGPIPE  # as a tool killed by SIGPIPE (``yes | head``)


def main(argv: list[str] | None = None) -> int:
    """The ``companion`` command; a closed stdout (``companion gps-decode F | head``)
    ends it quietly with ``EXIT_BROKEN_PIPE``."""
    try:
        return _main(argv)
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_BROKEN_PIPE


def _main(argv: list[str] | None) -> int:
    argv = argtypes.join_negative_values(sys.argv[1:] if argv is None else argv, _VALUE_OPTIONS)
    args = _build_parser(_command_word(argv)).parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if hasattr(args, "func"):  # log salvage, review: self-contained commands
        return args.func(args)
    try:
        if args.command == "demo":
            cfg = _demo_config(args)
            if args.calibration is not None and not os.path.isfile(args.calibration):
                raise ConfigError("--calibration", f"{args.calibration}: no such file")
            from drivers.sim.trajectory import SCENARIOS

            if cfg.sim.scenario not in SCENARIOS:
                raise ConfigError("--scenario", f"unknown scenario {cfg.sim.scenario!r} (known: {', '.join(sorted(SCENARIOS))})")
            from drivers.sim.faults import FaultScript

            faults = args.fault  # parsed (drivers.sim.faults.parse_fault) by argparse
            with tempfile.TemporaryDirectory(prefix="companion-sim-") as tmp:
                # parameters set from a ground station last as long as the demo
                cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(
                    cfg.mavlink, params_file=os.path.join(tmp, "param-overrides.json")))
                # a stable name for the receiver, as udev gives /dev/serial/by-id/...:
                # the driver finds the receiver again after an unplug
                sim = _make_sim(cfg, gps_link_path=os.path.join(tmp, "gps0"))
                sim.start()
                script = FaultScript(sim, faults)
                try:
                    return _run_daemon(cfg, args.duration, sim, script)
                finally:
                    script.stop()
                    sim.stop()
        if args.command == "run":
            from companion.params import apply_overrides

            # the TOML plus the values set from a ground station (mavlink.params_file)
            cfg, overrides = apply_overrides(load_config(args.config))
            # a simulated part beside a real one is allowed (bench-testing one real sensor):
            # the simulated vehicle then stands in for the part configured "sim" only
            sim = _make_sim(cfg) if "sim" in (cfg.imu.backend, cfg.gps.backend) else None
            if args.check:
                return _check(cfg, args.config, sim, overrides)
            check_devices(cfg)  # the quick part of --check: the real parts' devices, the key
            if sim is not None:
                sim.start()
            try:
                return _run_daemon(cfg, args.duration, sim, overrides=overrides)
            finally:
                if sim is not None:
                    sim.stop()
    except ConfigError as exc:
        print(f"companion: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except DriverError as exc:
        # e.g. no MPU-9150 answering at the configured address: a wiring or config problem
        print(f"companion: device error: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    except OSError as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    return 0


if __name__ == "__main__":
    sys.exit(main())
