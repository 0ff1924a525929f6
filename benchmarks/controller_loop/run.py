"""Controller benchmark: loop timing at 1 kHz, and compensation quality on the paper's elevation task.

    .venv/bin/python benchmarks/controller_loop/run.py            # everything (~30 min on 2 cores)
    .venv/bin/python benchmarks/controller_loop/run.py --timing   # part A only (A1, A2, A3)
    .venv/bin/python benchmarks/controller_loop/run.py --realtime-sim   # part A3 only
    .venv/bin/python benchmarks/controller_loop/run.py --quality  # part B only

A. Timing at 1 kHz over --seconds (60) of wall clock, side by side:
   A1  the control law + safety filter + RPDO packing alone, paced at 1 kHz (no bus): compensated
       (passive mode: gravity, arm support, friction, misalignment -- the quasi-static model, one
       Newton step of its equilibrium estimate, refreshed at 250 Hz after the cycle's RPDOs as the
       loop does, gravity and friction every cycle) against PD only (feed-forward off).
   A2  the whole loop on a python-can bus (SYNC, TPDO wait, law, safety, RPDOs, master heartbeat,
       BLF log) against the five emulated drives on python-can's virtual bus, with the light stand-in
       plant (no physics) so that what is timed is the controller, at 1 kHz and at the profile's 500 Hz.
   Figures: compute per cycle (feedback in -> RPDOs out) p50/p99/max, wake-up lateness, cycles whose
   RPDOs left after the next SYNC was due (deadline misses), cycles without fresh feedback.
   A3  ``control --sim`` in real time at the profile's 500 Hz: the simulated device (emulated drives +
       the native-engine plant, relaxed participant) in its own process behind the socketcand hub,
       the controller in passive mode on Experiment IV for --seconds of run phase, with the
       profile's own watchdogs (a stale-feedback, heartbeat or overrun fault ends the session, as
       it would on the device): normal scheduling, and ``--rt-priority`` (SCHED_FIFO 10) where
       allowed.  Figures as A2 over the run phase, plus how the session ended.
   A4  (also ``--gaps`` alone) one whole real-time session -- device boot, configure, enable, 10 s
       of run, an injected EMCY (fault phase), shutdown -- and the largest gaps of the master's
       heartbeat and of SYNC in its bus log, against half the drives' consumer time (0x1016); with
       the loop's own SYNC (``[bus] sync_source = "loop"``, the default) and with SYNC on the
       interface's cyclic task (``"periodic"``: here python-can's sender thread, the socketcand
       client having no kernel cyclic sender).

B. Compensation quality in simulation (lock-step, the native-engine plant with the default parameters as the
   truth and the controller's model): Experiment IV (90 deg plane, elbow extended, 45 -> 120 -> 45 deg
   at 15 deg/s), passive joints locked and released.
   transparent  an active participant performs the task, the device follows: uncompensated (zero
                torque) against compensated (exoskeleton gravity + friction);
   passive      the device moves a relaxed arm: PD only against PD + feed-forward.
   Figures over the elevation cycle: mean |cuff force| (tissue, both cuffs), its radial part (across
   the segment) and axial part, mean |effective R2 torque| (the participant's load on R2: generalized
   tissue force on R2, which is what the paper's loaded-minus-unloaded R2 torque measures), the mean
   P1/P2 spring force (which the cuffs must carry whatever R1-R5 do: P1/P2 are proximal to every
   drive), and the humeral elevation reached.
   Variants (unless --no-variants): the transparent runs with the ``adapting`` participant (stiff only
   about the task's elevation axis), and with the P1/P2 springs a tenth as stiff (a design variant,
   in the controller's model and in the plant).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from machine_info import cpu_model, uptime_line  # noqa: E402


def _stats(x) -> dict:
    x = np.asarray(x) * 1e6
    return {"p50_us": float(np.percentile(x, 50)), "p99_us": float(np.percentile(x, 99)), "max_us": float(x.max())}


# ---------------------------------------------------------------------------- A1

def time_law(seconds: float, feedforward: bool, hz: float = 1000.0) -> dict:
    from coexos_id.control import cia402
    from coexos_id.control.profile import load_profile
    from coexos_id.control.safety import SafetyLayer
    from coexos_id.control.session import make_law
    from coexos_id.experiments import protocol
    from coexos_id.model import params
    prof = load_profile(real_bus=False).with_sync_hz(hz)
    spec = protocol.experiment("IV", released=True)
    law = make_law(prof, "passive", params.default_params(), spec, feedforward=feedforward)
    safety = SafetyLayer(prof)
    q_ref, qd_ref = law.q_ref, law.qd_ref
    law.start(q_ref[0], 1)
    safety.start_ramp(0)
    law.comp.terms(q_ref[0], np.zeros(5), n_iter=40)
    T = 1.0 / hz
    n = int(seconds * hz)
    compute, late = np.empty(n), np.empty(n)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for k in range(n):
        tick = t0 + k * T
        d = tick - time.perf_counter()
        if d > 0:
            time.sleep(d)
        wake = time.perf_counter()
        i = k % len(q_ref)
        q = q_ref[i] + 1e-3 * rng.standard_normal(5)
        w = qd_ref[i]
        safety.check_feedback(k, q, w, np.zeros(5, int), np.full(5, 0x227))
        tau = safety.limit(law(i, q, w, safety.gain(k)))
        pm = cia402.torque_to_permille(tau, prof.rated_torque_nm)
        frames = [cia402.RPDO1.pack(0x0F, int(x)) for x in pm]
        end = time.perf_counter()
        compute[k], late[k] = end - wake, wake - tick
        del frames
        law.refresh(q)                    # the model refresh, after the RPDOs (as the loop does)
    return {"cycles": n, "compute": _stats(compute), "late": _stats(late),
            "deadline_misses": int(((late + compute) > T).sum()), "faults": [e.line() for e in safety.events]}


# ---------------------------------------------------------------------------- A2

def time_bus_loop(seconds: float, hz: float = 1000.0, bus_log: bool = True) -> dict:
    from coexos_id.control.profile import load_profile
    from coexos_id.control.session import SessionConfig, run_session
    from coexos_id.experiments import protocol
    prof = load_profile(real_bus=False).with_sync_hz(hz)
    # timing, not a safety test: watchdogs wide open so that a late frame does not end the run
    prof = dataclasses.replace(prof, safety=dataclasses.replace(prof.safety, stale_feedback_cycles=100_000,
                                                                soft_start_s=0.5),
                               bus=dataclasses.replace(prof.bus, heartbeat_timeout_ms=5000,
                                                       drive_consumer_timeout_ms=5000),
                               estop=dataclasses.replace(prof.estop, timeout_ms=5000))
    with tempfile.TemporaryDirectory() as tmp:
        res = run_session(SessionConfig(params_path=None, mode="passive", profile_path=prof, sim=True, realtime=True,
                                        plant="light", spec=protocol.experiment("IV", released=True),
                                        duration_s=seconds, out_dir=Path(tmp) / "s", write_trial=False,
                                        bus_log=bus_log))
        r = res.run
        run = r.column("phase") == 2
        if not run.any():
            raise RuntimeError(f"the timed session never ran: {res.summary['safety_events'][:5]} "
                               f"refused: {res.summary['refused']}")
        out = {"cycles": int(run.sum()), "compute": _stats(r.column("compute_s")[run]),
               "late": _stats(r.column("late_s")[run]), "cycle_end": _stats(r.column("end_s")[run]),
               "deadline_misses": int((r.column("end_s")[run] > 1.0 / hz).sum()),
               "stale_cycles": int((r.column("fresh")[run] < 0.5).sum()), "skipped_ticks": r.skipped_ticks,
               "faults": res.summary["safety_events"][:5]}
    return out


# ---------------------------------------------------------------------------- A3

def time_realtime_sim(seconds: float, rt_priority: int | None = None) -> dict:
    from coexos_id.control.profile import load_profile
    from coexos_id.control.session import SessionConfig, run_session
    from coexos_id.experiments import protocol
    prof = load_profile(real_bus=False)
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        res = run_session(SessionConfig(params_path=None, mode="passive", profile_path=prof, sim=True, realtime=True,
                                        spec=protocol.experiment("IV"), duration_s=seconds, out_dir=Path(tmp) / "s",
                                        write_trial=False, rt_priority=rt_priority))
    r = res.run
    run = r.column("phase") == 2
    T = prof.bus.period_s
    out = {"rt_priority": rt_priority, "wall_s": time.time() - t0, "cycles": int(run.sum()),
           "planned_cycles": int(round(seconds / T)), "all_cycles": len(r.column("phase")),
           "events": res.summary["safety_events"][:3], "skipped_ticks": r.skipped_ticks}
    if run.any():
        out.update(compute=_stats(r.column("compute_s")[run]), late=_stats(r.column("late_s")[run]),
                   cycle_end=_stats(r.column("end_s")[run]), deadline_misses=int((r.column("end_s")[run] > T).sum()),
                   stale_cycles=int((r.column("fresh")[run] < 0.5).sum()))
    return out


def _print_a3(a3: dict) -> None:
    print(f"{'A3 control --sim, 500 Hz, real watchdogs':46s}{'p50 us':>9}{'p99 us':>9}{'misses':>9}{'stale':>7}"
          f"{'run':>7}{'of':>7}")
    for name, r in a3.items():
        if "skipped" in r:
            print(f"  {name}: not run ({r['skipped']})")
            continue
        if "compute" in r:
            c = r["compute"]
            print(f"  {name:44s}{c['p50_us']:9.0f}{c['p99_us']:9.0f}{r['deadline_misses']:9d}{r['stale_cycles']:7d}"
                  f"{r['cycles']:7d}{r['planned_cycles']:7d}")
            print(f"    RPDOs out p50/p99 {r['cycle_end']['p50_us']:.0f}/{r['cycle_end']['p99_us']:.0f} us after the "
                  f"SYNC was due; wake-up lateness p50/p99 {r['late']['p50_us']:.0f}/{r['late']['p99_us']:.0f} us; "
                  f"{r['skipped_ticks']} periods skipped")
        print("    ended by: " + "; ".join(r["events"]) if r["events"] else "    ran to the end, no safety event")


def realtime_sim_runs(seconds: float) -> dict:
    """A3 with normal scheduling, then with SCHED_FIFO where this user may."""
    from coexos_id.control import realtime
    out = {"normal scheduling": time_realtime_sim(seconds)}
    try:
        realtime.check_fifo_priority(10)
    except PermissionError as e:
        out["--rt-priority 10"] = {"skipped": str(e)}
    else:
        out["--rt-priority 10"] = time_realtime_sim(seconds, rt_priority=10)
    return out


# ---------------------------------------------------------------------------- A4

def session_gaps(seconds: float = 10.0, rt_priority: int | None = None, sync_source: str = "loop") -> dict:
    """A4: one real-time ``control --sim`` session from boot to shutdown -- the device process boots,
    configure, enable, run ``seconds``, an injected drive EMCY (the fault phase), shutdown -- and the
    largest gaps of the master's heartbeat (0x700 + master id) and of SYNC in its bus log, against
    the drives' consumer time (0x1016): each must stay below half of it.  ``sync_source``: the
    profile's ``[bus] sync_source`` ("loop" or "periodic")."""
    import dataclasses
    from coexos_id.control.buslog import largest_gaps
    from coexos_id.control.profile import load_profile
    from coexos_id.control.session import SessionConfig, run_session
    from coexos_id.control.sim.faults import FaultSpec
    from coexos_id.experiments import protocol
    prof = load_profile(real_bus=False)
    prof = dataclasses.replace(prof, bus=dataclasses.replace(prof.bus, sync_source=sync_source))
    b = prof.bus
    start_s = prof.safety.rest_check_s * 2 + 0.3                  # rest check and enable, on SYNC time
    fault = FaultSpec.parse(f"emcy@{start_s + seconds:.2f}:R3")
    with tempfile.TemporaryDirectory() as tmp:
        res = run_session(SessionConfig(params_path=None, mode="passive", profile_path=prof, sim=True, realtime=True,
                                        spec=protocol.experiment("IV"), duration_s=seconds + 5.0,
                                        out_dir=Path(tmp) / "s", write_trial=False, rt_priority=rt_priority,
                                        faults=(fault,)))
        gaps = largest_gaps(Path(tmp) / "s" / "bus.blf", (0x700 + b.master_node_id, 0x080))
    hb, sync = gaps[0x700 + b.master_node_id], gaps[0x080]
    return {"rt_priority": rt_priority, "sync_source": sync_source, "consumer_time_ms": b.drive_consumer_timeout_ms,
            "heartbeat_period_ms": b.master_heartbeat_ms, "sync_period_ms": b.period_s * 1e3,
            "heartbeat_frames": hb["frames"], "heartbeat_largest_gap_ms": 1e3 * (hb["largest_gap_s"] or float("nan")),
            "heartbeat_gap_at_s": hb["at_s"], "sync_frames": sync["frames"],
            "sync_largest_gap_ms": 1e3 * (sync["largest_gap_s"] or float("nan")), "sync_gap_at_s": sync["at_s"],
            "run_cycles": res.run.run_cycles, "skipped_ticks": res.run.skipped_ticks,
            "events": res.summary["safety_events"][:3], "load_average": uptime_line()}


def _print_a4(r: dict) -> None:
    half = r["consumer_time_ms"] / 2
    print(f"  master heartbeat: {r['heartbeat_frames']} frames, largest gap {r['heartbeat_largest_gap_ms']:.1f} ms "
          f"(at {r['heartbeat_gap_at_s']:.2f} s; period {r['heartbeat_period_ms']} ms, half the consumer time {half:g} ms)")
    print(f"  SYNC: {r['sync_frames']} frames, largest gap {r['sync_largest_gap_ms']:.1f} ms (at {r['sync_gap_at_s']:.2f} s; "
          f"period {r['sync_period_ms']:g} ms); {r['run_cycles']} run cycles; ended by: {'; '.join(r['events']) or '-'}")


# ---------------------------------------------------------------------------- B

def quality_run(mode: str, feedforward: bool, released: bool, participant: str | None = None,
                p12_scale: float = 1.0) -> dict:
    """``p12_scale``: the P1/P2 spring stiffness times this, in the controller's model and the plant
    alike (a design variant of the device; 1 = the default parameters)."""
    from coexos_id.control.profile import load_profile
    from coexos_id.control.session import SessionConfig, run_session
    from coexos_id.experiments import protocol
    from coexos_id.model import paramfile, params
    spec = protocol.experiment("IV", released=released)
    prof = load_profile(real_bus=False)
    participant = participant or ("active" if mode == "transparent" else "relaxed")
    p = params.default_params()
    if p12_scale != 1.0:
        k = p.device.sliders.stiffness_n_per_m
        p = params.with_values(p, ["sliders.P1.stiffness_n_per_m", "sliders.P2.stiffness_n_per_m"],
                               [float(k[0]) * p12_scale, float(k[1]) * p12_scale])
    # the active participant starts after the soft start; the run covers the whole task
    _, _, phase = protocol.reference(spec, prof.bus.period_s)
    duration = len(phase) * prof.bus.period_s + (prof.safety.soft_start_s + 1.0 if mode == "transparent" else 1.0)
    with tempfile.TemporaryDirectory() as tmp:
        params_path = paramfile.save(p, Path(tmp) / "params.json") if p12_scale != 1.0 else None
        t = time.time()
        res = run_session(SessionConfig(params_path=params_path, mode=mode, profile_path=prof, sim=True, realtime=False,
                                        spec=spec, participant=participant, feedforward=feedforward,
                                        duration_s=duration if mode == "transparent" else None,
                                        out_dir=Path(tmp) / "s", write_trial=False, plant_metrics=True))
        wall = time.time() - t
    h = res.device.arrays()
    t0 = res.device.task_started_at if mode == "transparent" else res.device.enabled_at
    T = prof.bus.period_s
    tt = h["t_s"] - t0
    k = np.clip(np.round(tt / T).astype(int), 0, len(phase) - 1)
    sel = (tt >= 0) & (tt < len(phase) * T) & (phase[k] >= 3)        # elevation, hold, descent
    F = h["tissue"][sel]                                                # (n, 2, 3) on the arm, cuff frame
    mag = np.linalg.norm(F, axis=2)
    radial = np.linalg.norm(F[:, :, :2], axis=2)
    axial = np.abs(F[:, :, 2])
    phi = np.degrees(h["phi_h"][sel])
    k12 = np.asarray(p.device.sliders.stiffness_n_per_m)[:2]
    spring = np.linalg.norm(k12 * h["d"][sel][:, :2], axis=1)               # P1/P2 spring force [N]
    return {"mode": mode, "participant": participant, "p12_n_per_m": k12.tolist(),
            "feedforward": feedforward, "released": released, "wall_s": wall,
            "p12_spring_n": float(spring.mean()),
            "samples": int(sel.sum()), "events": res.summary["safety_events"][:3],
            "force_n": mag.mean(axis=0).tolist(), "force_sum_n": float(mag.sum(axis=1).mean()),
            "radial_sum_n": float(radial.sum(axis=1).mean()), "axial_sum_n": float(axial.sum(axis=1).mean()),
            "effective_r2_nm": float(np.abs(h["interaction"][sel, 1]).mean()),
            "phi_deg": [float(phi.min()), float(phi.max())]}


def _pct(new, old):
    return 100.0 * (1.0 - new / old)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--timing", action="store_true")
    ap.add_argument("--quality", action="store_true")
    ap.add_argument("--realtime-sim", action="store_true", help="part A3 only")
    ap.add_argument("--gaps", action="store_true", help="part A4 only: a whole session's heartbeat and SYNC gaps")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    ap.add_argument("--no-variants", action="store_true",
                    help="part B without the adapting participant and the softer P1/P2 springs (8 runs, not 12)")
    args = ap.parse_args(argv)
    both = not (args.timing or args.quality or args.realtime_sim or args.gaps)
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)
    out = {"machine": f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}",
           "load_average_start": os.getloadavg(), "uptime_start": uptime_line()}
    print(f"machine: {out['machine']}; load average at start {out['load_average_start'][0]:.2f} "
          f"(other engineers share the CPU)")
    if args.timing or both:
        print(f"\nA. loop timing at 1 kHz over {args.seconds:g} s")
        a1 = {ff: time_law(args.seconds, ff) for ff in (True, False)}
        a2 = {hz: time_bus_loop(args.seconds, hz) for hz in (1000.0, 500.0)}
        out["A1"] = {("compensated" if k else "pd_only"): v for k, v in a1.items()}
        out["A2"] = {f"{hz:g}_hz": v for hz, v in a2.items()}
        print(f"{'compute per cycle':46s}{'p50 us':>9}{'p99 us':>9}{'max us':>9}{'misses':>9}{'of':>8}")
        for name, r in (("A1 law alone, compensated, 1 kHz", a1[True]), ("A1 law alone, PD only, 1 kHz", a1[False]),
                        ("A2 whole loop on the bus, 1 kHz", a2[1000.0]), ("A2 whole loop on the bus, 500 Hz", a2[500.0])):
            c = r["compute"]
            print(f"{name:46s}{c['p50_us']:9.0f}{c['p99_us']:9.0f}{c['max_us']:9.0f}{r['deadline_misses']:9d}"
                  f"{r['cycles']:8d}")
        for hz, r in a2.items():
            print(f"A2 {hz:g} Hz: wake-up lateness p50/p99 {r['late']['p50_us']:.0f}/{r['late']['p99_us']:.0f} us; "
                  f"RPDOs out p50/p99 {r['cycle_end']['p50_us']:.0f}/{r['cycle_end']['p99_us']:.0f} us after the "
                  f"cycle's SYNC was due; {r['stale_cycles']} cycles without fresh feedback; "
                  f"{r['skipped_ticks']} periods skipped" + (f"; faults {r['faults']}" if r["faults"] else ""))
    if args.timing or args.realtime_sim or both:
        print(f"\nA3. control --sim in real time at 500 Hz, {args.seconds:g} s of run phase")
        out["A3"] = realtime_sim_runs(args.seconds)
        _print_a3(out["A3"])
    if args.timing or args.gaps or both:
        print("\nA4. a whole real-time session (boot, configure, enable, run 10 s, fault, shutdown): gaps in bus.blf")
        out["A4"] = {}
        try:
            from coexos_id.control import realtime
            realtime.check_fifo_priority(10)
            fifo = None
        except PermissionError as e:
            fifo = str(e)
        for source in ("loop", "periodic"):
            out["A4"][f"sync_source {source}, normal scheduling"] = session_gaps(10.0, sync_source=source)
            out["A4"][f"sync_source {source}, --rt-priority 10"] = (
                {"skipped": fifo} if fifo else session_gaps(10.0, rt_priority=10, sync_source=source))
        for name, r in out["A4"].items():
            print(f"  {name}:" + (f" not run ({r['skipped']})" if "skipped" in r else ""))
            if "skipped" not in r:
                _print_a4(r)
    if args.quality or both:
        print("\nB. compensation quality, Experiment IV (lock-step simulation)")
        # (label, mode, participant, P1/P2 scale, released, compensated); each group's first row is its baseline
        groups = [[(f"{mode} {'released' if rel else 'locked'} {'compensated' if ff else 'uncompensated'}",
                    mode, None, 1.0, rel, ff) for rel in (False, True) for ff in (False, True)]
                  for mode in ("transparent", "passive")]
        if not args.no_variants:
            groups.append([("transparent, adapting participant, locked uncompensated", "transparent", "adapting", 1.0, False, False),
                           ("transparent, adapting participant, released compensated", "transparent", "adapting", 1.0, True, True)])
            groups.append([("transparent locked uncompensated (as above)", "transparent", None, 1.0, False, False),
                           ("transparent, P1/P2 springs x0.1, released uncompensated", "transparent", None, 0.1, True, False),
                           ("transparent, P1/P2 springs x0.1, released compensated", "transparent", None, 0.1, True, True)])
        done, out["B"], table = {}, [], []
        for group in groups:
            rows = []
            for label, mode, part, scale, released, ff in group:
                key = (mode, part, scale if released else 1.0, released, ff)   # locked: P1/P2 do not move
                if key not in done:
                    done[key] = quality_run(mode, ff, released, participant=part, p12_scale=scale)
                    out["B"].append(dict(done[key], label=label))
                r = done[key]
                rows.append((label, r))
                print(f"  {label:58s} |F| {r['force_sum_n']:6.1f} N (radial {r['radial_sum_n']:5.1f}, axial "
                      f"{r['axial_sum_n']:5.1f}; P1/P2 springs {r['p12_spring_n']:5.1f})  eff. R2 "
                      f"{r['effective_r2_nm']:5.2f} N*m  phi {r['phi_deg'][0]:.0f}-{r['phi_deg'][1]:.0f} deg"
                      f"  [{r['wall_s']:.0f} s]" + (f"  events: {r['events']}" if r["events"] else ""))
            table.append(rows)
        print("\n  reduction against the group's uncompensated run with the passive joints locked (its first row):")
        print(f"  {'':58s}{'|F|':>8}{'radial':>8}{'axial':>8}{'eff. R2':>9}")
        for rows in table:
            base = rows[0][1]
            for label, r in rows[1:]:
                print(f"  {label:58s}{_pct(r['force_sum_n'], base['force_sum_n']):7.1f}%"
                      f"{_pct(r['radial_sum_n'], base['radial_sum_n']):7.1f}%{_pct(r['axial_sum_n'], base['axial_sum_n']):7.1f}%"
                      f"{_pct(r['effective_r2_nm'], base['effective_r2_nm']):8.1f}%")
    out["load_average_end"] = os.getloadavg()
    out["uptime_end"] = uptime_line()
    print(f"\nload average at the end {out['load_average_end'][0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
