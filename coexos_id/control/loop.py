"""The control loop: one thread, NumPy and Pinocchio only -- no JAX, no file I/O.

Each cycle ``k`` (period ``T`` from the profile)::

    sleep until t0 + k T          (real time; the lock-step simulation skips the sleep)
    SYNC                          drives sample and answer with their TPDOs (sync_source = "periodic":
                                  instead, wait for SYNC k of the interface's cyclic task; cycle.py)
    wait for the TPDOs            at most feedback_wait_fraction * T
    faults from the receive side  EMCY, error frames, heartbeat watchdog, e-stop
    feedback checks               limits, spikes, staleness (safety layer)
    phase / control law           rest check -> enable -> run (soft start) -> stop; fault: quick stop
    torque filter                 clamp, slew limit, zero when faulted (safety layer)
    RPDO                          controlword + target torque of every drive
    log row -> queue              written by the writer thread
    model refresh                 the law's quasi-static model when due (modes.MODEL_UPDATE_HZ),
                                  after the RPDOs: not between feedback and command

The cyclic garbage collector is disabled while the loop runs (no collection pauses, no foreign
GC callbacks in the loop thread).

A fault seen in cycle ``k`` is in the RPDO of cycle ``k``: quick stop and zero torque go out
before SYNC ``k+1`` and act from it, i.e. within two control cycles of the event.
"""

from __future__ import annotations

import dataclasses
import gc
import threading
import time

import can
import numpy as np

from coexos_id.control import cia402
from coexos_id.control.bus import Master
from coexos_id.control.loopstate import Cycle, LoopState
from coexos_id.control.modes import ControlLaw, start_pose_problem
from coexos_id.control.profile import DeviceProfile
from coexos_id.control.runlog import LogWriter, Phase, RunResult, column_index, log_row
from coexos_id.control.safety import EStopInput, Fault, SafetyLayer, rest_mismatch
from coexos_id.model import names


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
    quick_stop_s: float = 0.2            # longest quick-stop ramp of the drives (0x6085/0x6087): wait for it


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
        self.w_per_unit = np.array([x.rad_s_per_velocity_unit for x in j])
        self.sensor_scale = np.array([x.sensor_nm_per_count for x in j])
        self.wait = profile.bus.feedback_wait_fraction * self.T
        self.rest_cycles = max(1, int(round(profile.safety.rest_check_s / self.T)))
        self.enable_cycles = max(1, int(round(profile.safety.enable_timeout_s / self.T)))
        self.grace_cycles = max(1, int(round(0.2 / self.T)))
        self.hb_cycles = max(1, int(round(profile.bus.master_heartbeat_ms * 1e-3 / self.T)))
        self.m_per_count = profile.draw_wire.m_per_count if profile.draw_wire is not None else None
        self.hb_names = [x.name for x in j] + ["draw-wire"]       # heartbeat watchdog's nodes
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
        register (JAX has one) -- the loop allocates no reference cycles, the collector catches up after.
        No collection here: the master's heartbeat is already running, and a full collection (~100 ms
        with the GIL held) would silence it for longer than the drives' consumer time; the session
        collects and freezes the heap before the heartbeat starts (``realtime.quiet_heap``)."""
        was_enabled = gc.isenabled()
        gc.disable()
        try:
            return self._run()
        finally:
            try:
                self.master.stop_sync()          # sync_source = "periodic": no SYNC after the last cycle
            finally:
                if was_enabled:
                    gc.enable()

    def _run(self) -> RunResult:
        """The cycles: sense, the phase's rule (a phase entered in a cycle runs in that cycle too),
        actuate, log."""
        st = self._start()
        while st.phase != Phase.DONE:
            c = self._sense(st)
            if self.safety.faulted and st.phase not in (Phase.FAULT, Phase.DONE):
                st.phase, st.fault_k = Phase.FAULT, st.k
            if self._stop.is_set() and st.phase in (Phase.REST, Phase.ENABLE, Phase.RUN):
                st.phase, st.stop_k = Phase.STOP, st.k
            for phase, rule in ((Phase.REST, self._rest), (Phase.ENABLE, self._enable), (Phase.RUN, self._task),
                                (Phase.STOP, self._stopping), (Phase.FAULT, self._faulted)):
                if st.phase == phase:
                    rule(st, c)
            self._actuate(st, c)
            self.writer.put(self._log_row(st, c))
            self._after(st, c)
            st.k += 1
        rows = self.writer.close()
        run_cycles = int((rows[:, column_index("phase")] == Phase.RUN).sum()) if len(rows) else 0
        return RunResult(rows, list(self.safety.events), st.enabled_cycle, run_cycles, self.T, self.writer.dropped,
                         self.refused, self.skipped_ticks, self.cfg.realtime)

    def _start(self) -> "LoopState":
        cfg, T, n = self.cfg, self.T, 5
        n_run = self._run_cycles()
        self.skipped_ticks = 0
        return LoopState(
            n_run=n_run, t0=time.perf_counter(),
            max_cycles=(n_run + 4 * self.rest_cycles + 4 * self.enable_cycles
                        + int(round((cfg.fault_hold_s + 2 * cfg.stop_s) / T))),
            rest_tau=np.zeros((self.rest_cycles, n)), rest_w=np.zeros((self.rest_cycles, n)),
            cw=np.full(n, cia402.CW_DISABLE_VOLTAGE, np.int64))

    # -- sense ---------------------------------------------------------------------------------
    def _wait_for_tick(self, st: "LoopState") -> tuple[float, float]:
        """Sleep until this cycle's tick on the grid ``t0 + k T`` (real time); ``(tick, lateness)``."""
        T = self.T
        tick = st.t0 + st.k * T
        if not self.cfg.realtime:
            return tick, 0.0
        delay = tick - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif -delay > T:                 # a whole period lost: restart the grid, never burst SYNCs
            missed = int(-delay // T)
            self.skipped_ticks += missed
            st.t0 += missed * T
            tick = st.t0 + st.k * T
        return tick, time.perf_counter() - tick

    def _send_sync(self, st: "LoopState") -> tuple[float, float, bool]:
        """``sync_source = "loop"``: this cycle's SYNC at its tick; ``(tick, lateness, sent)``."""
        tick, late = self._wait_for_tick(st)
        try:
            self.master.sync(st.k)
            return tick, late, True
        except can.CanError as e:
            self.safety.trip(Fault.SEND_ERROR, st.k, f"SYNC not sent: {e}")
            return tick, late, False                 # no SYNC, no TPDOs: nothing to wait for

    def _wait_for_sync(self, st: "LoopState") -> tuple[float, float, bool]:
        """``sync_source = "periodic"``: wait for this cycle's SYNC from the interface's cyclic task
        (``cycle.py``); a later one means whole cycles were lost: the loop takes up the bus's cycle
        (``skipped_ticks``), as it restarts its grid in the loop-driven mode.  ``(tick, lateness, seen)``
        with the tick at the SYNC's arrival."""
        master, k = self.master, st.k
        if k == 0:
            try:
                master.start_sync()
            except can.CanError as e:
                self.safety.trip(Fault.SEND_ERROR, k, f"cyclic SYNC not started: {e}")
        seen = master.wait_sync(k, 2 * self.T + self.wait if self.cfg.realtime else self.cfg.lockstep_wait_s)
        if seen is None:
            self.safety.trip(Fault.SEND_ERROR, k, f"no SYNC from the interface's cyclic task for cycle {k} "
                             f"(sync_source = \"periodic\"): the task stopped, or the interface does not show "
                             f"the master its own cyclic frames")
            now = time.perf_counter()
            return now, 0.0, False
        if seen > k:
            self.skipped_ticks += seen - k
            st.k = seen
        tick = master.clock.seen_at
        return tick, time.perf_counter() - tick, True

    def _sense(self, st: "LoopState") -> "Cycle":
        """SYNC, the feedback, the faults of the receive side and the feedback checks."""
        safety, master = self.safety, self.master
        tick, late, synced = self._wait_for_sync(st) if master.periodic_sync else self._send_sync(st)
        k = st.k
        wait = (tick + self.wait - time.perf_counter()) if self.cfg.realtime else self.cfg.lockstep_wait_s
        fresh = master.wait_feedback(wait if synced else 0.0)
        t_fb = time.perf_counter()
        fb = master.snapshot()
        for fault, joint, detail in master.pending():
            safety.trip(fault, k, detail, joint)
        now = master.now()
        for i, why in master.watchdog.check(now):
            safety.trip(Fault.HEARTBEAT if "silent" in why else Fault.NMT_STATE, k, why,
                        self.hb_names[i] if i < len(self.hb_names) else None)
        if self.estop is not None:
            why = self.estop.check(now)
            if why is not None:
                safety.trip(Fault.ESTOP, k, why)
        q = cia402.counts_to_rad(fb.position_counts, self.cpr, self.dirn, self.zero)
        w = fb.velocity_counts_s * self.w_per_unit          # 0x606C in the profile's unit and side
        tau_s = fb.torque_permille * self.sensor_scale       # the profile's torque sensor of each joint
        age = np.where(fb.rx_cycle.min(axis=1) < 0, k + 1, k - fb.rx_cycle.min(axis=1))
        # a drive that was just sent the fault-reset edge needs a moment; brakes hold meanwhile
        safety.check_feedback(k, q, w, age, fb.statusword,
                              check_status=not (st.phase == Phase.REST and k - st.grace_k < self.grace_cycles))
        c_states = [cia402.state_of(int(sw)) for sw in fb.statusword]
        self._check_states(st, c_states, k)
        d_m = None
        if self.m_per_count is not None and fb.draw_wire_cycle >= k - safety.stale_cycles:
            d_m = fb.draw_wire_counts * self.m_per_count
        return Cycle(tick=tick, late=late, fresh=fresh, t_fb=t_fb, now=now, statusword=fb.statusword,
                     q=q, w=w, tau_s=tau_s, d_m=d_m, states=c_states)

    def _check_states(self, st: "LoopState", states: list, k: int) -> None:
        """A drive that quick-stops or faults on its own (0x6007 on a lost heartbeat, its own fault
        reaction) is a fault in every phase, and in RUN so is any state but OPERATION ENABLED: the
        loop must not keep sending enable operation to a drive that stopped."""
        if st.phase in (Phase.FAULT, Phase.STOP, Phase.DONE):
            return
        for j, s in zip(names.ACTIVE_JOINTS, states):
            if s in (cia402.QUICK_STOP, cia402.FAULT_REACTION) or (st.phase == Phase.RUN and s != cia402.ENABLED):
                self.safety.trip(Fault.DRIVE_STOPPED, k, f"drive in {s} ({st.phase.name})", j)

    # -- the phases' rules ---------------------------------------------------------------------
    def _rest(self, st: "LoopState", c: "Cycle") -> None:
        """Brakes on, drives walked to SWITCHED ON; the torque sensors compared with the model."""
        k, law = st.k, self.law
        st.cw = np.array([cia402.controlword_towards(s, cia402.SWITCHED_ON) for s in c.states])
        if all(s == cia402.SWITCHED_ON for s in c.states):
            c.warm = st.rest_k % law.model_every == 0   # warm the equilibrium estimate (after the RPDOs)
            st.rest_tau[st.rest_k % self.rest_cycles], st.rest_w[st.rest_k % self.rest_cycles] = c.tau_s, c.w
            st.rest_k += 1
            if st.rest_k >= 2 * self.rest_cycles:       # first half settles, second half is compared
                self._rest_check(st, c)
        elif k - st.phase_k > self.enable_cycles:
            self.safety.trip(Fault.ENABLE, k, "drives did not reach SWITCHED ON: "
                             + ", ".join(f"{j} {s}" for j, s in zip(names.ACTIVE_JOINTS, c.states)))
        if st.reset_edge:
            st.cw = np.where([s == cia402.FAULT for s in c.states], cia402.CW_FAULT_RESET, st.cw)
            st.reset_edge = False

    def _rest_check(self, st: "LoopState", c: "Cycle") -> None:
        """The rest check's verdict: refuse the start (sensors vs model, start pose), or enable."""
        k, law = st.k, self.law
        # the model at rest: the last warm-up's (a cycle or two ago, the brakes holding the pose)
        t = st.rest_terms if st.rest_terms is not None else law.comp.terms(c.q, _ZEROS5)
        model = t.gravity_nm + t.support_nm + t.misalignment_nm
        problems = rest_mismatch(self.profile, c.q, st.rest_w, st.rest_tau, model)
        pose = start_pose_problem(c.q, law.q_ref[0], self.cfg.start_tolerance_rad) if law.q_ref is not None else None
        if problems:
            self.safety.trip(Fault.REST_MISMATCH, k, "; ".join(problems))
            self.refused = "; ".join(problems)
        elif pose:
            self.safety.trip(Fault.START_POSE, k, pose)
            self.refused = pose
        else:
            st.phase, st.phase_k = Phase.ENABLE, k
            law.start(c.q, blend_cycles=max(1, int(round(self.profile.safety.soft_start_s / self.T))), terms=t)

    def _enable(self, st: "LoopState", c: "Cycle") -> None:
        """SWITCHED ON -> OPERATION ENABLED under a PD hold of the pose."""
        k = st.k
        st.cw = np.array([cia402.controlword_towards(s, cia402.ENABLED) for s in c.states])
        c.tau = self.law(0, c.q, c.w, 0.0, c.d_m)
        c.law_called = True
        if all(s == cia402.ENABLED for s in c.states):
            st.phase, st.task0, st.enabled_cycle = Phase.RUN, k, k
            self.safety.start_ramp(k)
        elif k - st.phase_k > self.enable_cycles:
            self.safety.trip(Fault.ENABLE, k, "drives did not reach OPERATION ENABLED: "
                             + ", ".join(f"{j} {s}" for j, s in zip(names.ACTIVE_JOINTS, c.states)))

    def _task(self, st: "LoopState", c: "Cycle") -> None:
        """The mode's control law, its feed-forward ramped in by the soft start."""
        kt = st.k - st.task0
        c.gain = self.safety.gain(st.k)
        st.cw = np.full(5, cia402.CW_ENABLE_OPERATION)
        c.tau = self.law(kt, c.q, c.w, c.gain, c.d_m)
        c.law_called = True
        if self.law.q_ref is not None:
            c.ref = self.law.reference(kt)[0]
        if kt >= st.n_run:
            st.phase, st.stop_k = Phase.STOP, st.k

    def _stopping(self, st: "LoopState", c: "Cycle") -> None:
        """Controlled stop: disable operation (brakes), then disable voltage."""
        c.tau = _ZEROS5
        stop_cycles = max(1, int(round(self.cfg.stop_s / self.T)))
        st.cw = np.array([cia402.controlword_towards(s, cia402.SWITCHED_ON) for s in c.states])
        if st.k - st.stop_k >= stop_cycles:
            st.cw = np.full(5, cia402.CW_DISABLE_VOLTAGE)
        if st.k - st.stop_k >= 2 * stop_cycles:
            st.phase = Phase.DONE

    def _faulted(self, st: "LoopState", c: "Cycle") -> None:
        """Quick stop and zero torque, latched until an explicit reset with every cause gone."""
        k, cfg = st.k, self.cfg
        c.tau = _ZEROS5
        st.qs_k = np.where([s == cia402.QUICK_STOP for s in c.states], np.where(st.qs_k < 0, k, st.qs_k), -1)
        st.cw = np.array([cia402.fault_controlword(s, int(sw), (k - qk) * self.T, cfg.quick_stop_s)
                          for s, sw, qk in zip(c.states, c.statusword, st.qs_k)])
        if self._reset.is_set():
            self._reset.clear()
            clear = (not self.master.watchdog.check(c.now)
                     and (self.estop is None or self.estop.check(c.now) is None))
            if self.safety.reset(clear):      # drives in FAULT get the fault-reset edge in REST
                st.phase, st.phase_k, st.rest_k, st.reset_edge, st.grace_k = Phase.REST, k, 0, True, k
                st.rest_terms = None
                self.refused = None
        elif cfg.stop_on_fault and k - st.fault_k >= int(round(cfg.fault_hold_s / self.T)):
            st.phase = Phase.DONE
        elif k >= st.max_cycles:
            st.phase = Phase.DONE

    # -- actuate and log -----------------------------------------------------------------------
    def _actuate(self, st: "LoopState", c: "Cycle") -> None:
        """The torque filter, the RPDOs (and the master's heartbeat), the deadline check."""
        k, safety = st.k, self.safety
        c.out = safety.limit(c.tau)
        try:
            self.master.command(st.cw, cia402.torque_to_permille(c.out, self.rated))
            if k % self.hb_cycles == 0:
                self.master.heartbeat()          # lock-step only; in real time the periodic task sends it
        except can.CanError as e:
            safety.trip(Fault.SEND_ERROR, k, f"RPDO not sent: {e}")
        c.t_end = time.perf_counter()
        # deadlines matter once the brakes are off (the rest phase's first model solve is slow); with
        # the cyclic SYNC a miss is the next SYNC seen before the RPDOs left, on the bus's own clock
        late = self.master.sync_passed(k) if self.master.periodic_sync else c.t_end > c.tick + self.T
        safety.check_timing(k, self.cfg.realtime and st.phase in (Phase.ENABLE, Phase.RUN) and late)

    def _after(self, st: "LoopState", c: "Cycle") -> None:
        """Model work of the cycle once its RPDOs are out (off the path from feedback to command):
        the rest phase's equilibrium warm-up (one Newton step per model refresh), the law's refresh."""
        if c.warm:
            st.rest_terms = self.law.comp.terms(c.q, _ZEROS5)
        if c.law_called:
            self.law.refresh(c.q, c.d_m)

    def _log_row(self, st: "LoopState", c: "Cycle") -> np.ndarray:
        k = st.k
        values = {"cycle": k, "t_s": k * self.T, "wall_s": time.time(), "late_s": c.late,
                  "compute_s": c.t_end - c.t_fb, "end_s": c.t_end - c.tick, "phase": int(st.phase), "gain": c.gain,
                  "faulted": float(self.safety.faulted), "fresh": float(c.fresh), "q": c.q, "w": c.w,
                  "sensor": c.tau_s, "cmd": c.tau, "out": c.out, "controlword": st.cw, "statusword": c.statusword,
                  "ref": c.ref}
        terms = self.law.last_terms
        if terms is not None and st.phase == Phase.RUN:
            values.update(gravity=terms.gravity_nm, support=terms.support_nm, friction=terms.friction_nm,
                          misalignment=terms.misalignment_nm)
        return log_row(values)


_ZEROS5 = np.zeros(5)
