"""A controlled session end to end: profile + parameters -> bus -> loop -> BLF, trial, control log.

Everything that reads or writes files happens here, before and after the loop.  A task the device
may not run (``task_check``: walls, speed, acceleration, torque) is refused before anything starts.
:func:`run_trials` runs a session file's trials one after the other, each into ``out_dir/<trial id>/``.
A profile with ``[bus] layout = "two"`` runs on one python-can bus per channel (``session_buses``;
``channel = "can0,can1"`` on the device) and its trial is decoded channel by channel (``canlog``).
Outputs in ``out_dir`` (refused if it exists, unless ``overwrite``)::

    bus.blf              every frame sent and received (finalised on a clean stop)
    trial.parquet        the session as a trial (trialio), decoded from bus.blf: fit data
    control_log.parquet  per cycle: timing, phase, gains, commands, model terms
    summary.json         configuration, safety events, timing, time offsets between streams
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from coexos_id.control import canlog, realtime, session_buses
from coexos_id.control.bus import Master
from coexos_id.control.buslog import BusLog
from coexos_id.control.loop import ControlLoop, LoopConfig
from coexos_id.control.profile import DEFAULT_PROFILE, DeviceProfile, load_profile
from coexos_id.control.runlog import LOG_COLUMNS, RunResult
from coexos_id.control.safety import EStopInput, SafetyLayer
from coexos_id.fileio import write_atomic, write_json_atomic
from coexos_id.model import names


@dataclasses.dataclass(frozen=True)
class SessionConfig:
    params_path: Path | None               # identified parameters (None: the defaults)
    mode: str = "passive"
    profile_path: Path | DeviceProfile = DEFAULT_PROFILE   # a file, or an already loaded profile
    duration_s: float | None = None
    sim: bool = False
    interface: str = "socketcan"
    channel: str = "can0"                  # layout "two": both, in the profile's order ("can0,can1")
    bus_kwargs: tuple = ()                 # extra python-can arguments, (key, value) pairs
    sync_hz: float | None = None
    spec: object = None                    # the task: protocol.TrialSpec or session_plan.SessionTrial
                                           # (default: Experiment IV, locked)
    session: tuple[str, str] | None = None  # (session file's name, trial id) of a session's trial: its meta
    participant: str = "relaxed"           # simulation only
    effort: float = 1.0                    # simulation only
    faults: tuple = ()                     # simulation only: sim.faults.FaultSpec
    plant_params_path: Path | None = None  # simulation only: the "true" parameters (default: params_path)
    out_dir: Path = Path("out/control")
    overwrite: bool = False
    side: str = "right"
    sex: str = "male"
    realtime: bool = True
    seed: int = 0
    stop_on_fault: bool = True
    write_trial: bool = True
    feedforward: bool = True               # False: the uncompensated baseline (benchmarks)
    lockstep_wait_s: float = 0.5           # lock-step simulation: feedback wait per cycle
    plant: str = "mujoco"                  # simulation: "mujoco", or "light" (timing the controller alone)
    bus_log: bool = True                   # False only to time the loop without the BLF writer (no trial then)
    rt_priority: int | None = None         # real time: SCHED_FIFO priority of the loop (and simulated device)
    plant_metrics: bool = False            # lock-step simulation: the tissue's load on the drives per SYNC
                                           # (device.arrays()["interaction"]; ~0.2 ms per SYNC)


@dataclasses.dataclass
class SessionResult:
    run: RunResult
    out_dir: Path
    summary: dict
    device: object = None                  # the SimDevice (simulation), for the plant's truth
    master: object = None


def _spec(cfg: SessionConfig):
    from coexos_id.experiments import protocol
    return cfg.spec if cfg.spec is not None else protocol.experiment("IV")


def prepare_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
        if not out.is_dir():
            raise FileExistsError(f"{out} exists and is not a directory")
        for name in ("bus.blf", "trial.parquet", "control_log.parquet", "summary.json"):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


def make_law(profile: DeviceProfile, mode: str, p, spec, *, side="right", sex="male", feedforward=True):
    """Compensator + control law of ``mode`` for task ``spec`` at the profile's control rate."""
    from coexos_id.control.compensation import Compensator
    from coexos_id.control.modes import ControlLaw
    from coexos_id.experiments import protocol
    cond = spec.condition()
    comp = Compensator(p, side=side, sex=sex, locked=np.asarray(cond.lock), strapped=np.asarray(cond.strapped))
    q_ref = qd_ref = None
    if mode in ("passive", "assist"):
        q_ref, qd_ref, _ = protocol.reference(spec, profile.bus.period_s)
    return ControlLaw(profile, mode, comp, q_ref, qd_ref, feedforward=feedforward)


def run_session(cfg: SessionConfig, *, on_ready=None) -> SessionResult:
    """Run one session; ``on_ready(loop)`` is called just before the loop starts (e.g. to hook stop)."""
    if cfg.realtime:
        realtime.configure_threads()
        if cfg.rt_priority:
            realtime.check_fifo_priority(cfg.rt_priority)    # PermissionError: refused before anything starts
    from coexos_id.control.sim.faults import MASTER_SIDE, FaultyBus, SyncClock
    from coexos_id.control.sim.service import start_pose
    from coexos_id.model import paramfile
    from coexos_id.model import params as params_lib
    spec = _spec(cfg)
    profile = _session_profile(cfg)
    if not cfg.sim:
        session_buses.channel_names(cfg.channel, profile)    # a count unlike the layout: refused first
    p = paramfile.load(cfg.params_path) if cfg.params_path else params_lib.default_params()
    check_task(cfg, profile, spec, p)            # refused before anything is opened or written
    law = make_law(profile, cfg.mode, p, spec, side=cfg.side, sex=cfg.sex, feedforward=cfg.feedforward)
    law.comp.terms(start_pose(spec), np.zeros(5), n_iter=40)   # solve the model once before the loop
    out = Path(cfg.out_dir)
    prepare_out_dir(out, cfg.overwrite)
    truth = paramfile.load(cfg.plant_params_path) if (cfg.sim and cfg.plant_params_path) else p
    # one python-can bus per channel of the layout; real time: SCHED_FIFO from here on
    inner, device, child = session_buses.open_buses(cfg, profile, spec, truth)
    try:
        bus_log = BusLog(out / "bus.blf") if cfg.bus_log else None
    except BaseException:
        _close_device(device, child)
        realtime.normal_priority()
        raise
    master_faults = [f for f in cfg.faults if f.kind in MASTER_SIDE]
    clock = SyncClock(profile.bus.period_s)
    master_bus = ([FaultyBus(b, master_faults, clock, count_sync=k == 0) for k, b in enumerate(inner)]
                  if master_faults else inner)
    estop = (EStopInput(profile.estop.timeout_ms * 1e-3, profile.estop.required) if profile.estop is not None else None)
    master = Master(profile, master_bus, bus_log=bus_log, estop=estop, sync_time=cfg.sim and not cfg.realtime)
    loop = ControlLoop(profile, master, law, SafetyLayer(profile),
                       LoopConfig(mode=cfg.mode, duration_s=cfg.duration_s, realtime=cfg.realtime,
                                  stop_on_fault=cfg.stop_on_fault, lockstep_wait_s=cfg.lockstep_wait_s), estop=estop)
    close_problems: list[str] = []
    t_start = time.time()
    heap = realtime.quiet_heap()                 # no collection (~80 ms, GIL held) from the first heartbeat on
    heap.__enter__()
    try:
        master.connect()
        master.configure()
        master.start()
        if on_ready is not None:
            on_ready(loop)
        result = loop.run()
    finally:
        close_problems = master.close()
        _close_device(device, child)
        if bus_log is not None:
            bus_log.close()
        heap.__exit__(None, None, None)
        realtime.normal_priority()
    summary = _summary(cfg, profile, spec, result, close_problems, t_start, bus_log)
    if cfg.write_trial and cfg.bus_log:
        summary["trial"] = _write_trial(cfg, profile, spec, result, law, out, summary)
    _write_control_log(out / "control_log.parquet", result)
    write_json_atomic(out / "summary.json", summary)
    return SessionResult(result, out, summary, device, master)


def run_trials(cfg: SessionConfig, trials, session_name: str, *, on_ready=None, on_result=None) -> list[SessionResult]:
    """A session's trials (``session_plan.SessionTrial``) in order, each into ``cfg.out_dir/<trial id>/``
    with its own condition.  Every trial's task and folder is checked before the first starts
    (nothing is written if one is refused); a trial that ends on a safety event or is refused ends
    the session.  ``on_result(trial, result)`` after each."""
    from coexos_id.model import paramfile
    from coexos_id.model import params as params_lib
    profile = _session_profile(cfg)
    if not cfg.sim:
        session_buses.channel_names(cfg.channel, profile)
    outs = [Path(cfg.out_dir) / t.id for t in trials]
    if not cfg.overwrite and (taken := [str(o) for o in outs if o.exists()]):
        raise FileExistsError(f"{', '.join(taken)} exist(s); pass --overwrite to replace")
    p = paramfile.load(cfg.params_path) if cfg.params_path else params_lib.default_params()
    refused = [e for t in trials if (e := task_refusal(dataclasses.replace(cfg, session=(session_name, t.id)),
                                                        profile, t, p))]
    if refused:
        from coexos_id.control.task_check import TaskError
        raise TaskError("\n".join(refused))
    results = []
    for t, out in zip(trials, outs):
        res = run_session(dataclasses.replace(cfg, profile_path=profile, sync_hz=None, spec=t, out_dir=out,
                                              session=(session_name, t.id)), on_ready=on_ready)
        results.append(res)
        if on_result is not None:
            on_result(t, res)
        if res.summary["safety_events"] or res.summary.get("refused"):
            break
    return results


def check_task(cfg: SessionConfig, profile: DeviceProfile, spec, p) -> None:
    """Refuse (:class:`task_check.TaskError`) a reference the device may not run: walls, speed,
    acceleration, torque (``task_check``), over the part of it the run phase covers."""
    if refusal := task_refusal(cfg, profile, spec, p):
        from coexos_id.control.task_check import TaskError
        raise TaskError(refusal)


def task_refusal(cfg: SessionConfig, profile: DeviceProfile, spec, p) -> str | None:
    """Why the device may not run the task of mode ``cfg.mode`` (None: it may; a mode without a
    reference always may)."""
    if cfg.mode not in ("passive", "assist"):
        return None
    from coexos_id.control.task_check import task_problems
    problems = task_problems(profile, spec, p, side=cfg.side, sex=cfg.sex, mode=cfg.mode, duration_s=cfg.duration_s)
    if not problems:
        return None
    what = f"trial {cfg.session[1]} of {cfg.session[0]}" if cfg.session else f"Experiment {spec.experiment}"
    return (f"the task ({what}) is beyond the limits of {profile.path.name}; nothing was started:\n  "
            + "\n  ".join(problems))


def _session_profile(cfg: SessionConfig) -> DeviceProfile:
    profile = (cfg.profile_path if isinstance(cfg.profile_path, DeviceProfile)
               else load_profile(cfg.profile_path, real_bus=not cfg.sim))
    if cfg.sync_hz is not None:
        profile = profile.with_sync_hz(cfg.sync_hz)
        if not cfg.sim:
            from coexos_id.control.profile import check_schedule
            check_schedule(profile)
    return profile


def _close_device(device, child) -> None:
    from coexos_id.control.sim.service import stop_child
    if device is not None:
        device.stop()
    if child is not None:
        stop_child(child)


def _write_trial(cfg: SessionConfig, profile: DeviceProfile, spec, result: RunResult, law, out: Path,
                 summary: dict) -> dict:
    """``trial.parquet`` decoded from ``bus.blf``; the summary's ``trial`` entry (or the reason there is none)."""
    try:
        meta = _trial_meta(cfg, profile, spec, summary)
        imp = canlog.import_can_log(out / "bus.blf", profile, on_gap="truncate",
                                    passive_locked=all(j in spec.locked for j in names.SLIDERS[:3]), meta=meta,
                                    sync_period_s=profile.bus.period_s if (cfg.sim and not cfg.realtime) else None)
        if law.q_ref is not None:
            _add_reference(imp, result)
        from coexos_id.data import trialio
        trialio.write_trial(out / "trial.parquet", imp.columns, imp.meta, overwrite=True)
        return {"path": str(out / "trial.parquet"), **{k: imp.report[k] for k in (
            "samples", "sample_rate_hz", "duration_s", "time_offsets", "truncated_at_s")}}
    except canlog.CanLogError as e:
        return {"error": str(e)}


def _add_reference(imp, result: RunResult) -> None:
    """``ref_R*_rad`` of the trial: the commanded pose of each sample (the start pose before the run,
    the last one after it), matched by SYNC index = control cycle."""
    k0 = imp.report["first_sync_index"]
    n = len(imp.columns["time_s"])
    cycles = result.column("cycle").astype(int)
    ref = result.columns("ref", "_rad")
    good = np.isfinite(ref).all(axis=1)
    if not good.any():
        return
    idx = np.clip(np.searchsorted(cycles, k0 + np.arange(n)), 0, len(cycles) - 1)
    first, last = np.flatnonzero(good)[[0, -1]]
    pick = np.where(idx < first, first, np.where(idx > last, last, idx))
    filled = ref.copy()
    for i in range(first + 1, len(filled)):            # hold the last commanded pose through gaps
        if not good[i]:
            filled[i] = filled[i - 1]
    for j, name in enumerate(names.ACTIVE_JOINTS):
        imp.columns[f"ref_{name}_rad"] = filled[pick, j]


def _trial_meta(cfg, profile, spec, summary) -> dict:
    return {"experiment": spec.experiment, "plane_deg": spec.plane_deg, "elbow_deg": spec.elbow_deg,
            "locked": list(spec.locked), "strapped": list(spec.strapped), "side": cfg.side,
            "protocol": protocol_meta(spec), "control_mode": cfg.mode, **_session_meta(cfg),
            "params_file": str(cfg.params_path) if cfg.params_path else "defaults",
            "simulated": cfg.sim, "participant": cfg.participant if cfg.sim else "real",
            "safety_events": summary["safety_events"]}


def protocol_meta(spec) -> dict:
    """The task as the trial's ``protocol`` metadata: a paper trial's fields, or a session trial's entry
    as the session file has it (``session_plan.session_document``)."""
    from coexos_id.experiments import protocol, session_plan
    if isinstance(spec, protocol.TrialSpec):
        return dataclasses.asdict(spec)
    return session_plan.session_document(session_plan.Session((spec,)))["trial"][0]


def _session_meta(cfg) -> dict:
    return {"session": {"file": cfg.session[0], "trial": cfg.session[1]}} if cfg.session else {}


def _summary(cfg, profile, spec, result: RunResult, close_problems, t_start, bus_log=None) -> dict:
    return {"format": "coexos-id/control-session", "version": 1, "started_epoch_s": t_start,
            "mode": cfg.mode, "simulated": cfg.sim, "interface": "virtual (simulated device)" if cfg.sim else cfg.interface,
            "channel": cfg.channel, "profile": str(profile.path), "sync_hz": profile.bus.sync_hz,
            "params_file": str(cfg.params_path) if cfg.params_path else "defaults",
            "experiment": spec.experiment, "locked": list(spec.locked), "strapped": list(spec.strapped),
            **_session_meta(cfg), "participant": cfg.participant if cfg.sim else None,
            "faults_injected": [dataclasses.asdict(f) for f in cfg.faults],
            "refused": result.refused, "enabled_cycle": result.enabled_cycle, "run_cycles": result.run_cycles,
            "safety_events": [e.line() for e in result.events], "timing": result.timing(),
            "log_rows_dropped": result.dropped_log_rows, "close_problems": close_problems,
            "bus_log_dropped": bus_log.dropped if bus_log is not None else 0,
            "bus_log_errors": (bus_log.errors[:5] if bus_log is not None else [])}


def _write_control_log(path: Path, result: RunResult) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq
    table = pa.table({c: pa.array(result.log[:, i]) for i, c in enumerate(LOG_COLUMNS)})
    table = table.replace_schema_metadata({b"coexos-id": json.dumps(
        {"format": "coexos-id/control-log", "version": 1, "period_s": result.period_s}).encode()})
    write_atomic(path, lambda tmp: pq.write_table(table, str(tmp), compression="zstd"))
