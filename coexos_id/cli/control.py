"""Subcommands of the controller: control, sim-device, import-can."""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
from pathlib import Path

from coexos_id.cli import argtypes


def _spec_args(p: argparse.ArgumentParser) -> None:
    from coexos_id.experiments import protocol
    g = p.add_argument_group("task (the paper's protocol; also the trial's metadata)")
    g.add_argument("--experiment", choices=protocol.EXPERIMENTS, default=None,
                   help="the paper's experiment the task follows (default: IV)")
    g.add_argument("--plane", type=float, default=None, metavar="DEG", help="elevation plane (default 90)")
    g.add_argument("--elbow", type=float, default=None, metavar="DEG", help="elbow angle alpha (180 = extended)")
    g.add_argument("--released", action="store_true", help="Experiment IV with the passive joints released")
    g.add_argument("--speed", type=float, default=None, metavar="DEG_S", help="mean elevation speed [deg/s] (default: 15)")
    g.add_argument("--spec-json", default=None, help=argparse.SUPPRESS)


def _spec(args):
    from coexos_id.cli.errors import UserError
    from coexos_id.experiments import protocol
    if args.spec_json:
        from coexos_id.control.sim.service import spec_from_json
        try:
            return spec_from_json(args.spec_json)
        except (ValueError, TypeError, KeyError) as e:
            raise UserError(f"--spec-json: not a task ({e})") from None
    experiment = args.experiment or "IV"
    if args.released and experiment != "IV":
        raise UserError("--released applies to Experiment IV only")
    try:
        return protocol.experiment(experiment, args.plane, args.elbow, released=True if args.released else None,
                                   speed_deg_s=15.0 if args.speed is None else args.speed)
    except ValueError as e:
        raise UserError(str(e)) from None


def _session_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("task from a session file (coexos-id design; instead of --experiment ... --speed)")
    g.add_argument("--session", type=Path, default=None, metavar="FILE.toml",
                   help="run the trials of a session file: with --sim every trial in order, each into OUT/<trial "
                        "id>/ with its own locks and straps; on the device one trial at a time (--trial)")
    g.add_argument("--trial", default=None, metavar="ID",
                   help="the session's trial to run, into OUT/<ID>/ (required on the device: the locks and straps "
                        "are changed by hand between trials; default with --sim: every trial)")


def _session_trials(args):
    """``(session file's name, trials to run)`` of ``--session/--trial``, or None without ``--session``."""
    from coexos_id.cli.errors import UserError
    from coexos_id.experiments import session_plan
    if args.session is None:
        if args.trial is not None:
            raise UserError("--trial names a trial of a session file: give --session FILE.toml")
        return None
    given = [o for o, v in (("--experiment", args.experiment), ("--plane", args.plane), ("--elbow", args.elbow),
                            ("--speed", args.speed)) if v is not None] + (["--released"] if args.released else [])
    if given:
        raise UserError(f"--session gives the task; {', '.join(given)} cannot be used with it")
    try:
        session = session_plan.load_session(args.session)
        if args.trial is not None:
            return args.session.name, [session.trial(args.trial)]
    except session_plan.SessionError as e:
        raise UserError(str(e) if str(e).startswith(str(args.session)) else f"{args.session}: {e}") from None
    if not args.sim:
        raise UserError(f"--session on the device needs --trial ID (one of {[t.id for t in session.trials]}): "
                        "the locks and straps are changed by hand between trials; --sim runs them all")
    return args.session.name, list(session.trials)


def _rt_priority_arg(p) -> None:
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="real-time scheduling (SCHED_FIFO, priority 1-99) for the control loop, its bus threads "
                        "and the simulated device, so other processes cannot delay a cycle; needs root or "
                        "CAP_SYS_NICE (default: normal scheduling)")


def _sim_args(g) -> None:
    from coexos_id.control.profile import PARTICIPANTS
    g.add_argument("--participant", choices=PARTICIPANTS, default=None,
                   help="simulated participant: relaxed (the device carries the arm), active (moves along the "
                        "task, holding the humerus's orientation stiffly) or adapting (active, but stiff only about "
                        "the task's elevation axis); default relaxed in passive mode, active otherwise")
    g.add_argument("--effort", type=argtypes.number("fraction of the arm's weight", lo=0.0, hi=2.0), default=1.0,
                   metavar="F",
                   help="active participant's strength, fraction of their own arm's weight they carry "
                        "(default: %(default)s)")
    g.add_argument("--fault", action="append", default=[], metavar="KIND@T[:ARG][/DUR]",
                   help="inject a fault at T s of SYNC time: frame_loss@T:P, delay@T:S, drive_fault@T:R2, emcy@T:R2, "
                        "heartbeat_stop@T:R4, encoder_spike@T:R2[=RAD], bus_off@T, estop@T, quick_stop@T:R2 "
                        "(the drive stops on its own) (repeatable; default: none)")
    g.add_argument("--seed", type=int, default=0,
                   help="seed of the simulated sensors' noise and of random faults (default: %(default)s)")


def _faults(texts):
    from coexos_id.cli.errors import UserError
    from coexos_id.control.sim.faults import FaultSpec
    try:
        return tuple(FaultSpec.parse(t) for t in texts)
    except ValueError as e:
        raise UserError(str(e)) from None


def _bus_options(items):
    from coexos_id.cli.errors import UserError
    out = []
    for it in items:
        key, sep, value = it.partition("=")
        if not sep or not key:
            raise UserError(f"--bus-option {it!r}: expected KEY=VALUE")
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            pass
        out.append((key, value))
    return tuple(out)


def register(sub) -> None:
    from coexos_id.control.profile import DEFAULT_PROFILE, MODES

    p = sub.add_parser("control", help="run the compensating controller on the device (or the simulated device)",
                       description="Every run writes OUT/bus.blf, OUT/trial.parquet (fit data), "
                                   "OUT/control_log.parquet and OUT/summary.json (with --session: the same in "
                                   "OUT/<trial id>/ per trial).  A task beyond the device profile's limits (virtual "
                                   "walls, speed, acceleration, torque; its [task] table) is refused before anything "
                                   "starts.  Exit status 0: clean session; "
                                   "2: refused (bad input, profile, bus or nodes); 3: the session ended on a "
                                   "safety event (listed, and in summary.json).")
    p.add_argument("--params", type=Path, default=None, metavar="FILE.json",
                   help="identified parameters (coexos-id fit); default: the bundled defaults")
    p.add_argument("--profile", type=Path, default=DEFAULT_PROFILE, metavar="FILE.toml",
                   help="device profile: drives, units, limits, bus (default: controller/coexos.toml; "
                        "controller/README.md, \"Drive families\")")
    p.add_argument("--mode", choices=MODES, default="passive",
                   help="what the controller does: passive carries the arm along the task, the others assist "
                        "or resist the participant (controller/README.md; default: %(default)s)")
    p.add_argument("--duration", type=argtypes.number("s", gt=0), default=None, metavar="S",
                   help="length of the run phase [s] (default: the task, passive/assist; required otherwise)")
    p.add_argument("--interface", default="socketcan", help="python-can interface of the device (default: %(default)s)")
    p.add_argument("--channel", default="can0",
                   help="python-can channel; a profile with [bus] layout = \"two\" needs both, in the profile's "
                        "channel order: --channel can0,can1 (default: %(default)s)")
    p.add_argument("--bus-option", action="append", default=[], metavar="KEY=VALUE",
                   help="extra python-can argument, e.g. --bus-option fd=false (repeatable; default: none)")
    p.add_argument("--sync-hz", type=float, default=None, metavar="HZ", help="control rate (profile's sync_hz)")
    p.add_argument("--side", choices=("right", "left"), default="right",
                   help="the arm the device is set up for (default: %(default)s)")
    p.add_argument("--no-feedforward", action="store_true",
                   help="disable the model feed-forward (uncompensated baseline: PD only / zero torque)")
    p.add_argument("--out", type=Path, default=Path("out/control"), metavar="DIR",
                   help="where the session's bus log, trial and summary go (default: %(default)s)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier session's files in DIR")
    _rt_priority_arg(p)
    _spec_args(p)
    _session_args(p)
    g = p.add_argument_group("simulation")
    g.add_argument("--sim", action="store_true", help="run against the simulated device instead of the bus")
    g.add_argument("--lockstep", action="store_true",
                   help="simulate in this process as fast as the CPU allows, each cycle waiting for the plant "
                        "(deterministic; default: the simulated device runs in real time in its own process)")
    g.add_argument("--plant-params", type=Path, default=None, metavar="FILE.json",
                   help="the simulated device's true parameters (default: --params): model error on purpose")
    _sim_args(g)
    p.set_defaults(run=run_control)
    _register_sim_device(sub)
    _register_import_can(sub)


def _register_sim_device(sub) -> None:
    from coexos_id.control.profile import DEFAULT_PROFILE

    p = sub.add_parser("sim-device", help="the simulated device: 5 CiA 402 drives + native-engine plant, real time, "
                                          "served to other processes on 127.0.0.1 (socketcand protocol)",
                       description="Run the simulated device on its own: five CiA 402 drives and the native-engine "
                                   "plant in real time, served on 127.0.0.1 only (python-can's socketcand "
                                   "interface) for a controller in another process (`control --interface "
                                   "socketcand --channel coexos-sim`).")
    p.add_argument("--params", type=Path, default=None, metavar="FILE.json", help="the plant's parameters")
    p.add_argument("--profile", type=Path, default=DEFAULT_PROFILE, metavar="FILE.toml",
                   help="device profile the simulated drives present (default: controller/coexos.toml)")
    p.add_argument("--port", type=int, default=29536,
                   help="TCP port on 127.0.0.1 (0: any free port; default: %(default)s)")
    p.add_argument("--channel", default="coexos-sim",
                   help="channel name clients open; a two-bus profile is served as NAME and NAME-2, the second "
                        "on PORT + 1 (default: %(default)s)")
    p.add_argument("--sync-hz", type=float, default=None, metavar="HZ",
                   help="expected control rate (the device adopts the master's 0x1006 anyway)")
    p.add_argument("--duration", type=argtypes.number("s", gt=0), default=None, metavar="S",
                   help="stop after S seconds (default: run until stdin closes or Ctrl-C)")
    p.add_argument("--side", choices=("right", "left"), default="right",
                   help="the simulated arm (default: %(default)s)")
    p.add_argument("--sex", choices=("male", "female"), default="male", help=argparse.SUPPRESS)
    p.add_argument("--plant", choices=("mujoco", "light"), default="mujoco",
                   help="light: a cheap stand-in plant without physics, for timing the controller alone "
                        "(default: %(default)s)")
    _rt_priority_arg(p)
    _spec_args(p)
    _sim_args(p)
    p.set_defaults(run=run_sim_device)


def _register_import_can(sub) -> None:
    from coexos_id.control.profile import DEFAULT_PROFILE

    p = sub.add_parser("import-can", help="CAN log (BLF, ASC, candump -l) -> trial file, with the time offsets "
                                          "between the streams",
                       description="Decode the bus log of a control session into a trial file: every SYNC is a "
                                   "sample, the drives' TPDOs after it its values (the device profile's PDO mapping "
                                   "and scaling). A log cut short or damaged is refused with what could be read "
                                   "(--partial imports the readable part); nothing is written on an error.")
    p.add_argument("log", type=Path, metavar="LOG", help="the bus log: .blf, .asc or candump -l .log")
    p.add_argument("--profile", type=Path, default=DEFAULT_PROFILE, metavar="FILE.toml",
                   help="device profile whose PDO mapping and scaling decode the log (default: controller/coexos.toml)")
    p.add_argument("--out", type=Path, required=True, metavar="TRIAL.parquet", help="the trial file to write")
    p.add_argument("--passive-locked", action="store_true",
                   help="P1-P3 were locked: d1-d3 = 0 when the log has no draw-wire frames")
    p.add_argument("--max-gap", type=argtypes.number("samples", lo=0, hi=10**6, integer=True), default=5,
                   metavar="N", help="interpolate gaps of at most N samples (default: %(default)s)")
    p.add_argument("--truncate", action="store_true", help="end the trial before a longer gap instead of failing")
    p.add_argument("--partial", action="store_true",
                   help="import the readable part of a log that is cut short or damaged (refused by default, "
                        "with what could be read)")
    p.add_argument("--sync-period", type=argtypes.number("SYNC period, s", gt=0, hi=10.0), default=None, metavar="S",
                   help="time samples as SYNC count x S instead of the time stamps (logs of `control --sim "
                        "--lockstep`, whose stamps are wall clock of a simulation that does not run in real time)")
    p.add_argument("--side", choices=("right", "left"), default="right",
                   help="the arm of the session (default: %(default)s)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing trial file")
    _spec_args(p)
    p.set_defaults(run=run_import_can)


def run_control(args) -> int:
    from coexos_id.cli.errors import UserError
    from coexos_id.control.bus import MasterError
    from coexos_id.control.profile import ProfileError
    from coexos_id.control.session import SessionConfig, run_session, run_trials
    planned = _session_trials(args)
    spec = planned[1][0] if planned else _spec(args)
    if args.mode in ("transparent", "resistance") and args.duration is None:
        raise UserError(f"--mode {args.mode} follows the participant, not a reference: give --duration S")
    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise UserError(f"--rt-priority must be 1-99, got {args.rt_priority}")
    if not args.sim and (args.lockstep or args.plant_params or args.fault or args.participant):
        raise UserError("--lockstep, --plant-params, --fault and --participant need --sim")
    participant = args.participant or ("relaxed" if args.mode == "passive" else "active")
    cfg = SessionConfig(params_path=args.params, mode=args.mode, profile_path=args.profile, duration_s=args.duration,
                        sim=args.sim, interface=args.interface, channel=args.channel,
                        bus_kwargs=_bus_options(args.bus_option), sync_hz=args.sync_hz, spec=spec,
                        participant=participant, effort=args.effort, faults=_faults(args.fault),
                        plant_params_path=args.plant_params, out_dir=args.out, overwrite=args.overwrite,
                        side=args.side, realtime=not args.lockstep, seed=args.seed,
                        feedforward=not args.no_feedforward, rt_priority=args.rt_priority)
    what = "simulated device" + (" (lock-step)" if args.lockstep else "") if args.sim else f"{args.interface}:{args.channel}"
    task = (f"session {planned[0]}, trial(s) {', '.join(t.id for t in planned[1])}" if planned else
            f"Experiment {spec.experiment} ({'released' if not spec.locked else 'locked ' + ','.join(spec.locked)})")
    print(f"control: mode {args.mode} on the {what}; {task}; Ctrl-C stops cleanly", file=sys.stderr)

    def on_ready(loop):
        signal.signal(signal.SIGINT, lambda *_: loop.request_stop())
        signal.signal(signal.SIGTERM, lambda *_: loop.request_stop())
    try:
        if planned:
            results = run_trials(cfg, planned[1], planned[0], on_ready=on_ready,
                                 on_result=lambda t, res: _report(args, res, f"trial {t.id}: "))
            if len(results) < len(planned[1]):
                print(f"stopped after trial {results[-1].summary['session']['trial']}: not run "
                      f"{[t.id for t in planned[1][len(results):]]}")
            return 0 if not any(r.summary["safety_events"] for r in results) else 3
        res = run_session(cfg, on_ready=on_ready)
    except (MasterError, ProfileError, PermissionError) as e:
        raise UserError(str(e)) from None
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    _report(args, res)
    return 0 if not res.summary["safety_events"] else 3


def _report(args, res, head: str = "") -> None:
    """What a session did, in a few lines on stdout."""
    s = res.summary
    for line in s["safety_events"]:
        print(f"{head}safety: {line}")
    t = s["timing"]
    if t.get("cycles") and args.lockstep:
        print(f"{head}ran {t['cycles']} cycles of {1e3 / s['sync_hz']:g} ms in lock-step (simulated time, no deadlines)")
    elif t.get("cycles"):
        print(f"{head}ran {t['cycles']} cycles at {s['sync_hz']:g} Hz: compute p50 {t['compute_p50_us']:.0f} us, "
              f"p99 {t['compute_p99_us']:.0f} us, {t['deadline_misses']} deadline misses, {t['stale_cycles']} stale")
    if s.get("refused"):
        print(f"{head}refused to start: {s['refused']}")
    if s.get("bus_log_dropped"):
        print(f"warning: {s['bus_log_dropped']} frames could not be written to bus.blf: {s['bus_log_errors'][:2]}")
    if args.sim and not args.lockstep and any(k in " ".join(s["safety_events"][:3]) for k in
                                              ("stale feedback", "heartbeat lost", "overrun")):
        print("hint: the controller or the simulated device fell behind real time (other processes busy on "
              "the CPU?); --rt-priority N schedules both first, --lockstep runs the same simulation "
              "deterministically")
    tr = s.get("trial", {})
    print(f"{head}wrote {res.out_dir}/bus.blf, control_log.parquet, summary.json"
          + (f", trial.parquet ({tr['samples']} samples)" if "samples" in tr else f" (no trial: {tr.get('error', 'not enabled')})"))


def run_sim_device(args) -> int:
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)
    from coexos_id.cli.errors import UserError
    from coexos_id.control.profile import ProfileError, load_profile
    from coexos_id.control.sim.service import serve_sim_device
    from coexos_id.model import paramfile
    from coexos_id.model import params as params_lib
    if args.port != 0 and not 1024 <= args.port <= 65535:
        raise UserError("--port must be 0 or 1024-65535")
    if args.plant == "light":
        args.participant = None
    try:
        profile = load_profile(args.profile, real_bus=False)
        if args.sync_hz is not None:
            profile = profile.with_sync_hz(args.sync_hz)
    except ProfileError as e:
        raise UserError(str(e)) from None
    p = paramfile.load(args.params) if args.params else params_lib.default_params()
    spec = _spec(args)
    participant = args.participant or "relaxed"
    try:
        dev = serve_sim_device(profile, p, spec, port=args.port, channel=args.channel, participant=participant,
                               effort=args.effort, faults=_faults(args.fault), side=args.side, sex=args.sex,
                               seed=args.seed, duration_s=args.duration, stop_on_stdin_eof=not sys.stdin.isatty(),
                               plant=args.plant, rt_priority=args.rt_priority)
    except (PermissionError, ValueError) as e:
        raise UserError(str(e)) from None
    except OSError as e:
        raise UserError(f"cannot serve on 127.0.0.1:{args.port}: {e}") from None
    print(f"sim-device: handled {dev.sync_count} SYNC frames", file=sys.stderr)
    return 0


def run_import_can(args) -> int:
    from coexos_id.cli.errors import UserError
    from coexos_id.control import canlog
    from coexos_id.control.profile import ProfileError, load_profile
    from coexos_id.data import trialio
    if args.out.exists() and not args.overwrite:
        raise UserError(f"{args.out} exists; pass --overwrite to replace it")
    try:
        profile = load_profile(args.profile, real_bus=False)
    except ProfileError as e:
        raise UserError(str(e)) from None
    spec = _spec(args)
    meta = {"experiment": spec.experiment, "plane_deg": spec.plane_deg, "elbow_deg": spec.elbow_deg,
            "locked": list(spec.locked), "strapped": list(spec.strapped), "side": args.side,
            "protocol": dataclasses.asdict(spec)}
    try:
        imp = canlog.import_can_log(args.log, profile, max_gap_samples=args.max_gap,
                                    on_gap="truncate" if args.truncate else "error",
                                    passive_locked=args.passive_locked, meta=meta, sync_period_s=args.sync_period,
                                    partial=args.partial)
    except canlog.CanLogError as e:
        raise UserError(str(e)) from None
    trialio.write_trial(args.out, imp.columns, imp.meta, overwrite=args.overwrite)
    for line in imp.lines():
        print(line)
    print(f"wrote {args.out}")
    return 0
