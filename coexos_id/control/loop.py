"""The control loop: one thread, NumPy and Pinocchio only -- no JAX, no file I/O.

Each cycle ``k`` (period ``T`` from the profile)::

    sleep until t0 + k T          (real time; the lock-step simulation skips the sleep)
    SYNC                          drives sample and answer with their TPDOs
    wait for the TPDOs            at most feedback_wait_fraction * T
    faults from the receive side  EMCY, error frames, heartbeat watchdog, e-stop
    feedback checks               limits, spikes, staleness (safety layer)
    phase / control law           rest check -> enable -> run (soft start) -> stop; fault: quick stop
    torque filter                 clamp, slew limit, zero when faulted (safety layer)
    RPDO                          controlword + target torque of every drive
    log row -> queue              written by the writer thread

The cyclic garbage collector is disabled while the loop runs (no collection pauses, no foreign
GC callbacks in the loop thread).

A fault seen in cycle ``k`` is in the RPDO of cycle ``k``: quick stop and zero torque go out
before SYNC ``k+1`` and act from it, i.e. within two control cycles of the event.
"""

from __future__ import annotations

import dataclasses
import enum
import gc
import queue
import threading
import time

import can
import numpy as np

from coexos_id.control import cia402
from coexos_id.control.bus import Master
from coexos_id.control.modes import ControlLaw, start_pose_problem
from coexos_id.control.profile import DeviceProfile
from coexos_id.control.safety import EStopInput, Fault, SafetyLayer, rest_mismatch
from coexos_id.model import names


class Phase(enum.IntEnum):
    REST = 0        # brakes on, drives SWITCHED ON: torque sensors vs model
    ENABLE = 1      # walking the CiA 402 state machine to OPERATION ENABLED
    RUN = 2         # the mode's control law, soft start
    STOP = 3        # controlled stop: disable operation (brakes), then disable voltage
    FAULT = 4       # quick stop, zero torque, latched
    DONE = 5


LOG_COLUMNS = (["cycle", "t_s", "wall_s", "late_s", "compute_s", "end_s", "phase", "gain", "faulted", "fresh"]
               + [f"q_{j}_rad" for j in names.ACTIVE_JOINTS] + [f"w_{j}_rad_s" for j in names.ACTIVE_JOINTS]
               + [f"sensor_{j}_nm" for j in names.ACTIVE_JOINTS] + [f"cmd_{j}_nm" for j in names.ACTIVE_JOINTS]
               + [f"out_{j}_nm" for j in names.ACTIVE_JOINTS] + [f"controlword_{j}" for j in names.ACTIVE_JOINTS]
               + [f"statusword_{j}" for j in names.ACTIVE_JOINTS] + [f"ref_{j}_rad" for j in names.ACTIVE_JOINTS]
               + [f"{t}_{j}_nm" for t in ("gravity", "support", "friction", "misalignment") for j in names.ACTIVE_JOINTS])
_COL = {c: i for i, c in enumerate(LOG_COLUMNS)}


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    mode: str
    duration_s: float | None = None      # of the RUN phase; None: the reference's length + 1 s
    realtime: bool = True
    lockstep_wait_s: float = 0.05        # feedback wait per cycle when not real time
    fault_hold_s: float = 0.5            # cycles kept after a fault (zero torque, quick stop), then the end
    stop_on_fault: bool = True
    start_tolerance_rad: float = 0.1
    stop_s: float = 0.1


class LogWriter:
    """Collects the loop's rows from a queue in its own thread (the loop only enqueues)."""

    def __init__(self, maxsize: int = 100_000):
        self.queue: queue.Queue = queue.Queue(maxsize)
        self.dropped = 0
        self._chunks: list[np.ndarray] = []
        self._thread = threading.Thread(target=self._run, name="control-log", daemon=True)
        self._thread.start()

    def put(self, row: np.ndarray) -> None:
        try:
            self.queue.put_nowait(row)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        rows = []
        while True:
            row = self.queue.get()
            if row is None:
                break
            rows.append(row)
            if len(rows) >= 1000:
                self._chunks.append(np.stack(rows))
                rows = []
        if rows:
            self._chunks.append(np.stack(rows))

    def close(self) -> np.ndarray:
        self.queue.put(None)
        self._thread.join()
        return np.concatenate(self._chunks) if self._chunks else np.zeros((0, len(LOG_COLUMNS)))


@dataclasses.dataclass
class RunResult:
    log: np.ndarray                      # (cycles, len(LOG_COLUMNS))
    events: list
    enabled_cycle: int | None
    run_cycles: int
    period_s: float
    dropped_log_rows: int
    refused: str | None                  # why the session never ran, if it did not
    skipped_ticks: int = 0               # whole periods lost to a late cycle (the grid restarts after them)
    realtime: bool = True                # False: lock-step simulation, no wall-clock deadlines

    def column(self, name: str) -> np.ndarray:
        return self.log[:, _COL[name]]

    def columns(self, prefix: str, suffix: str = "") -> np.ndarray:
        return np.stack([self.column(f"{prefix}_{j}{suffix}") for j in names.ACTIVE_JOINTS], axis=1)

    def timing(self) -> dict[str, float]:
        """Compute time per cycle (feedback in -> RPDO out), wake-up lateness, and deadline misses
        (RPDOs sent after the next cycle's SYNC was due) of the RUN phase."""
        run = self.column("phase") == Phase.RUN
        c = self.column("compute_s")[run]
        late = self.column("late_s")[run]
        if not len(c):
            return {"cycles": 0}
        if not self.realtime:
            return {"cycles": int(run.sum()), "lockstep": True, "compute_p50_us": float(np.percentile(c, 50) * 1e6),
                    "compute_p99_us": float(np.percentile(c, 99) * 1e6),
                    "stale_cycles": int((self.column("fresh")[run] < 0.5).sum())}
        cycle_end = self.column("end_s")[run]
        return {"cycles": int(run.sum()), "compute_p50_us": float(np.percentile(c, 50) * 1e6),
                "compute_p99_us": float(np.percentile(c, 99) * 1e6), "compute_max_us": float(c.max() * 1e6),
                "wake_late_p50_us": float(np.percentile(late, 50) * 1e6),
                "wake_late_p99_us": float(np.percentile(late, 99) * 1e6),
                "deadline_misses": int((cycle_end > self.period_s).sum()), "skipped_ticks": self.skipped_ticks,
                "cycle_end_p99_us": float(np.percentile(cycle_end, 99) * 1e6),
                "stale_cycles": int((self.column("fresh")[run] < 0.5).sum())}


class ControlLoop:
    def __init__(self, profile: DeviceProfile, master: Master, law: ControlLaw, safety: SafetyLayer,
                 config: LoopConfig, *, estop: EStopInput | None = None, writer: LogWriter | None = None):
        self.profile, self.master, self.law, self.safety, self.cfg = profile, master, law, safety, config
        self.estop = estop
        self.writer = writer or LogWriter()
        self.T = profile.bus.period_s
        self.rated = profile.rated_torque_nm
        j = profile.joints
        self.cpr = np.array([x.encoder_counts_per_rev for x in j], float)
        self.dirn = np.array([x.direction for x in j], float)
        self.zero = np.array([x.zero_offset_counts for x in j], float)
        self.wait = profile.bus.feedback_wait_fraction * self.T
        self.rest_cycles = max(1, int(round(profile.safety.rest_check_s / self.T)))
        self.enable_cycles = max(1, int(round(profile.safety.enable_timeout_s / self.T)))
        self.grace_cycles = max(1, int(round(0.2 / self.T)))
        self.hb_cycles = max(1, int(round(profile.bus.master_heartbeat_ms * 1e-3 / self.T)))
        self.m_per_count = profile.draw_wire.m_per_count if profile.draw_wire is not None else None
        self._stop = threading.Event()
        self._reset = threading.Event()
        self.refused: str | None = None

    def request_stop(self) -> None:
        """Controlled stop at the next cycle (thread-safe)."""
        self._stop.set()

    def request_reset(self) -> None:
        """Explicit reset of latched faults (thread-safe); honoured only when every cause is gone."""
        self._reset.set()

    def _run_cycles(self) -> int:
        if self.cfg.duration_s is not None:
            return int(round(self.cfg.duration_s / self.T))
        if self.law.length is None:
            raise ValueError(f"mode {self.law.mode!r} has no reference; give a duration")
        return self.law.length + int(round(1.0 / self.T))

    def run(self) -> RunResult:
        """Run the session's cycles.  The cyclic garbage collector is off meanwhile: a collection
        pauses whichever thread triggers it (milliseconds) and runs the callbacks other libraries
        register (JAX has one) -- the loop allocates no reference cycles, the collector catches up after."""
        was_enabled = gc.isenabled()
        gc.collect()
        gc.disable()
        try:
            return self._run()
        finally:
            if was_enabled:
                gc.enable()

    def _run(self) -> RunResult:
        cfg, safety, master, law = self.cfg, self.safety, self.master, self.law
        T, n = self.T, 5
        n_run = self._run_cycles()
        rest_tau = np.zeros((self.rest_cycles, n))
        rest_w = np.zeros((self.rest_cycles, n))
        rest_k = 0
        phase, phase_k = Phase.REST, 0
        enabled_cycle = None
        task0 = 0
        fault_k = None
        stop_k = None
        zeros5 = np.zeros(n)
        cw = np.full(n, cia402.CW_DISABLE_VOLTAGE, np.int64)
        reset_edge = False
        grace_k = -10**9
        max_cycles = n_run + 4 * self.rest_cycles + 4 * self.enable_cycles + int(round((cfg.fault_hold_s + 2 * cfg.stop_s) / T))
        hb_names = [j.name for j in self.profile.joints] + ["draw-wire"]
        t0 = time.perf_counter()
        k = 0
        self.skipped_ticks = 0
        while phase != Phase.DONE:
            tick = t0 + k * T
            if cfg.realtime:
                delay = tick - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                elif -delay > T:                 # a whole period lost: restart the grid, never burst SYNCs
                    missed = int(-delay // T)
                    self.skipped_ticks += missed
                    t0 += missed * T
                    tick = t0 + k * T
            wake = time.perf_counter()
            late = wake - tick if cfg.realtime else 0.0
            try:
                master.sync(k)
            except can.CanError as e:
                safety.trip(Fault.SEND_ERROR, k, f"SYNC not sent: {e}")
            wait = (tick + self.wait - time.perf_counter()) if cfg.realtime else cfg.lockstep_wait_s
            fresh = master.wait_feedback(wait)
            t_fb = time.perf_counter()
            fb = master.snapshot()
            for fault, joint, detail in master.pending():
                safety.trip(fault, k, detail, joint)
            now = master.now()
            for i, why in master.watchdog.check(now):
                safety.trip(Fault.HEARTBEAT if "silent" in why else Fault.NMT_STATE, k, why,
                            hb_names[i] if i < len(hb_names) else None)
            if self.estop is not None:
                why = self.estop.check(now)
                if why is not None:
                    safety.trip(Fault.ESTOP, k, why)
            q = cia402.counts_to_rad(fb.position_counts, self.cpr, self.dirn, self.zero)
            w = cia402.counts_s_to_rad_s(fb.velocity_counts_s, self.cpr, self.dirn)
            tau_s = cia402.permille_to_torque(fb.torque_permille, self.rated)
            age = np.where(fb.rx_cycle.min(axis=1) < 0, k + 1, k - fb.rx_cycle.min(axis=1))
            # a drive that was just sent the fault-reset edge needs a moment; brakes hold meanwhile
            safety.check_feedback(k, q, w, age, fb.statusword,
                                  check_status=not (phase == Phase.REST and k - grace_k < self.grace_cycles))
            d_m = None
            if self.m_per_count is not None and fb.draw_wire_cycle >= k - safety.stale_cycles:
                d_m = fb.draw_wire_counts * self.m_per_count
            states = [cia402.state_of(int(sw)) for sw in fb.statusword]
            gain = 0.0
            tau = zeros5
            ref = np.full(n, np.nan)

            if safety.faulted and phase not in (Phase.FAULT, Phase.DONE):
                phase, fault_k = Phase.FAULT, k
            if self._stop.is_set() and phase in (Phase.REST, Phase.ENABLE, Phase.RUN):
                phase, stop_k = Phase.STOP, k

            if phase == Phase.REST:
                cw = np.array([cia402.controlword_towards(s, cia402.SWITCHED_ON) for s in states])
                if all(s == cia402.SWITCHED_ON for s in states):
                    law.comp.terms(q, zeros5)                # warms the equilibrium estimate, ~1 Newton step/cycle
                    rest_tau[rest_k % self.rest_cycles], rest_w[rest_k % self.rest_cycles] = tau_s, w
                    rest_k += 1
                    if rest_k >= 2 * self.rest_cycles:       # first half settles, second half is compared
                        t = law.comp.terms(q, zeros5)
                        model = t.gravity_nm + t.support_nm + t.misalignment_nm
                        problems = rest_mismatch(self.profile, q, rest_w, rest_tau, model)
                        pose = start_pose_problem(q, law.q_ref[0], cfg.start_tolerance_rad) if law.q_ref is not None else None
                        if problems:
                            safety.trip(Fault.REST_MISMATCH, k, "; ".join(problems))
                            self.refused = "; ".join(problems)
                        elif pose:
                            safety.trip(Fault.START_POSE, k, pose)
                            self.refused = pose
                        else:
                            phase, phase_k = Phase.ENABLE, k
                            law.start(q, blend_cycles=max(1, int(round(self.profile.safety.soft_start_s / T))))
                elif k - phase_k > self.enable_cycles:
                    safety.trip(Fault.ENABLE, k, "drives did not reach SWITCHED ON: "
                                + ", ".join(f"{j} {s}" for j, s in zip(names.ACTIVE_JOINTS, states)))
                if reset_edge:
                    cw = np.where([s == cia402.FAULT for s in states], cia402.CW_FAULT_RESET, cw)
                    reset_edge = False
            if phase == Phase.ENABLE:
                cw = np.array([cia402.controlword_towards(s, cia402.ENABLED) for s in states])
                tau = law(0, q, w, 0.0, d_m)
                if all(s == cia402.ENABLED for s in states):
                    phase, task0, enabled_cycle = Phase.RUN, k, k
                    safety.start_ramp(k)
                elif k - phase_k > self.enable_cycles:
                    safety.trip(Fault.ENABLE, k, "drives did not reach OPERATION ENABLED: "
                                + ", ".join(f"{j} {s}" for j, s in zip(names.ACTIVE_JOINTS, states)))
            if phase == Phase.RUN:
                kt = k - task0
                gain = safety.gain(k)
                cw = np.full(n, cia402.CW_ENABLE_OPERATION)
                tau = law(kt, q, w, gain, d_m)
                if law.q_ref is not None:
                    ref = law.reference(kt)[0]
                if kt >= n_run:
                    phase, stop_k = Phase.STOP, k
            if phase == Phase.STOP:
                tau = zeros5
                stop_cycles = max(1, int(round(cfg.stop_s / T)))
                cw = np.array([cia402.controlword_towards(s, cia402.SWITCHED_ON) for s in states])
                if k - stop_k >= stop_cycles:
                    cw = np.full(n, cia402.CW_DISABLE_VOLTAGE)
                if k - stop_k >= 2 * stop_cycles:
                    phase = Phase.DONE
            if phase == Phase.FAULT:
                tau = zeros5
                cw = np.array([cia402.CW_QUICK_STOP if s == cia402.ENABLED else cia402.CW_DISABLE_VOLTAGE
                               for s in states])
                if self._reset.is_set():
                    self._reset.clear()
                    clear = (not master.watchdog.check(now)
                             and (self.estop is None or self.estop.check(now) is None))
                    if safety.reset(clear):      # drives in FAULT get the fault-reset edge in REST
                        phase, phase_k, rest_k, reset_edge, grace_k = Phase.REST, k, 0, True, k
                        self.refused = None
                elif cfg.stop_on_fault and k - fault_k >= int(round(cfg.fault_hold_s / T)):
                    phase = Phase.DONE
                elif k >= max_cycles:
                    phase = Phase.DONE

            out = safety.limit(tau)
            try:
                master.command(cw, cia402.torque_to_permille(out, self.rated))
                if k % self.hb_cycles == 0:
                    master.heartbeat()
            except can.CanError as e:
                safety.trip(Fault.SEND_ERROR, k, f"RPDO not sent: {e}")
            t_end = time.perf_counter()
            # deadlines matter once the brakes are off (the rest phase's first model solve is slow)
            safety.check_timing(k, cfg.realtime and phase in (Phase.ENABLE, Phase.RUN) and t_end > tick + T)

            terms = law.last_terms
            row = np.empty(len(LOG_COLUMNS))
            row[:10] = (k, k * T, time.time(), late, t_end - t_fb, t_end - tick, int(phase), gain,
                        float(safety.faulted), float(fresh))
            row[10:15], row[15:20], row[20:25], row[25:30], row[30:35] = q, w, tau_s, tau, out
            row[35:40], row[40:45], row[45:50] = cw, fb.statusword, ref
            if terms is not None and phase == Phase.RUN:
                row[50:55], row[55:60] = terms.gravity_nm, terms.support_nm
                row[60:65], row[65:70] = terms.friction_nm, terms.misalignment_nm
            else:
                row[50:70] = np.nan
            self.writer.put(row)
            k += 1
        rows = self.writer.close()
        run_cycles = int((rows[:, _COL["phase"]] == Phase.RUN).sum()) if len(rows) else 0
        return RunResult(rows, list(safety.events), enabled_cycle, run_cycles, T, self.writer.dropped, self.refused,
                         self.skipped_ticks, cfg.realtime)
