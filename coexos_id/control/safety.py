"""The safety layer: limits, slew rate, soft start, watchdogs and fault latching.

Pure logic with injected time (cycle numbers and seconds); the bus and the loop feed it.  Rules:

* per joint, every cycle: torque clamped to ``torque_limit_nm`` and slew-limited to
  ``slew_limit_nm_per_s``; a velocity above ``velocity_limit_rad_s``, a position outside
  ``[position_min_rad, position_max_rad]`` or a position step no motion within the velocity limit
  could make (an encoder spike) is a fault;
* feedback older than ``stale_feedback_cycles`` (lost or late TPDOs) is a fault;
* a drive heartbeat silent for ``heartbeat_timeout_ms`` or reporting an NMT state other than
  OPERATIONAL, a CiA 402 fault bit, an EMCY, bus-off or a bus error frame, a failed send and the
  e-stop are faults;
* any fault latches: from the cycle it is seen, every command is zero torque with a quick stop
  (the loop sends both in the same RPDO), until :meth:`SafetyLayer.reset` is called explicitly
  and the caller confirms every cause is gone;
* the compensation gain ramps in over ``soft_start_s`` after enabling, and the ramp does not start
  when the torque sensors at rest disagree with the model (:func:`rest_mismatch`).
"""

from __future__ import annotations

import dataclasses
import enum
import threading

import numpy as np

from coexos_id.control.profile import DeviceProfile
from coexos_id.model import names


class Fault(enum.Enum):
    HEARTBEAT = "heartbeat lost"
    NMT_STATE = "drive not NMT OPERATIONAL"
    DRIVE_FAULT = "CiA 402 drive fault"
    EMCY = "emergency message (EMCY)"
    STALE = "stale feedback"
    VELOCITY = "velocity limit"
    POSITION = "position limit"
    SPIKE = "encoder spike"
    BUS_OFF = "bus off"
    BUS_ERROR = "bus error frame"
    SEND_ERROR = "send error"
    ESTOP = "e-stop"
    OVERRUN = "control loop overrun"
    ENABLE = "drive did not enable"
    DRIVE_STOPPED = "drive left its commanded state on its own (quick stop, 0x6007)"
    REST_MISMATCH = "torque sensors disagree with the model at rest"
    START_POSE = "not at the task's start pose"


@dataclasses.dataclass(frozen=True)
class SafetyEvent:
    cycle: int
    time_s: float
    fault: Fault
    joint: str | None
    detail: str

    def line(self) -> str:
        where = f" {self.joint}" if self.joint else ""
        return f"cycle {self.cycle} (t = {self.time_s:.3f} s): {self.fault.value}{where}: {self.detail}"


class SafetyLayer:
    """Per-cycle checks and the torque filter of one session."""

    def __init__(self, profile: DeviceProfile):
        self.profile = profile
        self.dt = profile.bus.period_s
        self.tau_max = profile.array("torque_limit_nm")
        self.v_max = profile.array("velocity_limit_rad_s")
        self.q_lo = profile.array("position_min_rad")
        self.q_hi = profile.array("position_max_rad")
        self.slew_per_cycle = profile.array("slew_limit_nm_per_s") * self.dt
        res = 2.0 * np.pi / profile.array("encoder_counts_per_rev")
        self.spike_step = profile.safety.spike_margin * self.v_max * self.dt + 4.0 * res
        self.stale_cycles = profile.safety.stale_feedback_cycles
        self.soft_start_cycles = max(1, int(round(profile.safety.soft_start_s / self.dt)))
        self.events: list[SafetyEvent] = []
        self.active: list[SafetyEvent] = []
        self.saturated_cycles = np.zeros(5, dtype=np.int64)
        self.slewed_cycles = np.zeros(5, dtype=np.int64)
        self._last_out = np.zeros(5)
        self._last_q: np.ndarray | None = None
        self._last_fresh = np.zeros(5, bool)
        self._ramp_start: int | None = None
        self._overruns = 0

    # -- faults --------------------------------------------------------------------------------
    @property
    def faulted(self) -> bool:
        return bool(self.active)

    def trip(self, fault: Fault, cycle: int, detail: str, joint: str | None = None) -> None:
        """Latch a fault (once per fault and joint while latched)."""
        if any(e.fault is fault and e.joint == joint for e in self.active):
            return
        ev = SafetyEvent(cycle, cycle * self.dt, fault, joint, detail)
        self.events.append(ev)
        self.active.append(ev)
        self._ramp_start = None

    def reset(self, causes_cleared: bool) -> bool:
        """Explicit reset of the latched faults; refused (``False``) unless the caller confirms that
        every cause is gone (drives out of fault, heartbeats back, e-stop released)."""
        if not causes_cleared:
            return False
        self.active = []
        self._last_out = np.zeros(5)
        self._last_q = None
        self._overruns = 0
        return True

    def check_feedback(self, cycle: int, q, w, age_cycles, statusword, check_status: bool = True) -> None:
        """Limits and plausibility of one cycle's feedback (arrays (5,)).  ``check_status=False`` skips
        the CiA 402 fault bit (only while a fault reset is in progress with the brakes holding)."""
        q, w = np.asarray(q, float), np.asarray(w, float)
        age = np.asarray(age_cycles)
        for i, j in enumerate(names.ACTIVE_JOINTS):
            if age[i] > self.stale_cycles:
                self.trip(Fault.STALE, cycle, f"no feedback for {int(age[i])} cycles "
                          f"(limit {self.stale_cycles})", j)
            if check_status and int(statusword[i]) & 0x0008:
                self.trip(Fault.DRIVE_FAULT, cycle, f"statusword 0x{int(statusword[i]):04X}", j)
            if abs(w[i]) > self.v_max[i]:
                self.trip(Fault.VELOCITY, cycle, f"|{w[i]:.3f}| rad/s > {self.v_max[i]:g} rad/s", j)
            if not self.q_lo[i] <= q[i] <= self.q_hi[i]:
                self.trip(Fault.POSITION, cycle, f"{q[i]:.4f} rad outside [{self.q_lo[i]:g}, {self.q_hi[i]:g}]", j)
        # spikes: only between two consecutive fresh samples of a joint
        fresh = age == 0
        if self._last_q is not None:
            step = np.abs(q - self._last_q)
            for i in np.flatnonzero(fresh & self._last_fresh & (step > self.spike_step)):
                self.trip(Fault.SPIKE, cycle, f"position jumped {step[i]:.4f} rad in one cycle "
                          f"(at most {self.spike_step[i]:.4f} possible)", names.ACTIVE_JOINTS[i])
        self._last_q = q.copy()
        self._last_fresh = fresh.copy()

    def check_timing(self, cycle: int, overrun: bool) -> None:
        """Consecutive cycles that missed their deadline; more than the stale limit is a fault."""
        self._overruns = self._overruns + 1 if overrun else 0
        if self._overruns > self.stale_cycles:
            self.trip(Fault.OVERRUN, cycle, f"{self._overruns} consecutive cycles missed their deadline")

    # -- soft start ----------------------------------------------------------------------------
    def start_ramp(self, cycle: int) -> None:
        self._ramp_start = cycle

    def gain(self, cycle: int) -> float:
        """Compensation gain in [0, 1]: 0 before the ramp (and after any fault), 1 once it is done."""
        if self._ramp_start is None or self.faulted:
            return 0.0
        return float(min(1.0, max(0.0, (cycle - self._ramp_start) / self.soft_start_cycles)))

    # -- torque filter -------------------------------------------------------------------------
    def limit(self, tau_cmd) -> np.ndarray:
        """Torque to send: zero when faulted, else clamped and slew-limited. (5,) -> (5,)"""
        if self.faulted:
            self._last_out = np.zeros(5)
            return self._last_out.copy()
        tau = np.asarray(tau_cmd, float)
        if not np.isfinite(tau).all():
            tau = np.where(np.isfinite(tau), tau, 0.0)
        clamped = np.clip(tau, -self.tau_max, self.tau_max)
        self.saturated_cycles += clamped != tau
        out = np.clip(clamped, self._last_out - self.slew_per_cycle, self._last_out + self.slew_per_cycle)
        self.slewed_cycles += out != clamped
        self._last_out = out
        return out.copy()


def rest_mismatch(profile: DeviceProfile, q, w, tau_measured, tau_model) -> list[str]:
    """Problems of the rest check: joints moving, or torque sensors off the model.

    ``tau_measured``: (N, 5) samples at rest; their median is compared with ``tau_model`` (5,)
    within ``rest_tolerance_nm + rest_tolerance_fraction * |model|``.  Empty list = pass.
    """
    s = profile.safety
    problems = []
    w = np.asarray(w, float)
    moving = np.abs(w).max(axis=0) if w.ndim == 2 else np.abs(w)
    for i, j in enumerate(names.ACTIVE_JOINTS):
        if moving[i] > s.rest_velocity_rad_s:
            problems.append(f"{j} is not at rest (|velocity| up to {moving[i]:.3f} rad/s > {s.rest_velocity_rad_s:g})")
    med = np.median(np.asarray(tau_measured, float).reshape(-1, 5), axis=0)
    model = np.asarray(tau_model, float)
    tol = s.rest_tolerance_nm + s.rest_tolerance_fraction * np.abs(model)
    for i, j in enumerate(names.ACTIVE_JOINTS):
        if not np.isfinite(med[i]) or abs(med[i] - model[i]) > tol[i]:
            problems.append(f"{j}: torque sensor reads {med[i]:.2f} N*m at rest, the model predicts "
                            f"{model[i]:.2f} N*m (tolerance {tol[i]:.2f})")
    return problems


class HeartbeatWatchdog:
    """Consumer-side heartbeat monitoring (the canopen library has none): thread-safe, fed from the
    bus's receive thread, checked by the loop with its own clock."""

    def __init__(self, n: int, timeout_s: float):
        self.timeout_s = timeout_s
        self._last = np.full(n, np.nan)
        self._state = np.zeros(n, dtype=np.int64)
        self._heard = np.zeros(n, dtype=bool)
        self._lock = threading.Lock()

    def beat(self, i: int, nmt_state: int, now_s: float) -> None:
        with self._lock:
            self._last[i] = now_s
            self._state[i] = nmt_state & 0x7F
            self._heard[i] = True

    def arm(self, now_s: float) -> None:
        """Start watching: a node never heard from counts from now."""
        with self._lock:
            self._last = np.where(np.isnan(self._last), now_s, self._last)

    def check(self, now_s: float, required_state: int | None = 0x05, stale: bool = True) -> list[tuple[int, str]]:
        """``[(node index, problem)]`` for silent nodes (if ``stale``) and nodes in the wrong NMT state."""
        with self._lock:
            last, state, heard = self._last.copy(), self._state.copy(), self._heard.copy()
        out = []
        for i in range(len(last)):
            if np.isnan(last[i]):
                continue
            age = now_s - last[i]
            if stale and age > self.timeout_s:
                out.append((i, f"silent for {age * 1e3:.0f} ms (timeout {self.timeout_s * 1e3:.0f} ms)"))
            elif heard[i] and required_state is not None and state[i] != required_state:
                out.append((i, f"NMT state 0x{state[i]:02X}, expected 0x{required_state:02X}"))
        return out

    def last_beat(self, i: int) -> float:
        with self._lock:
            return float(self._last[i])


class EStopInput:
    """Software e-stop: pressed by code (``press``), by a CAN frame with a non-zero first byte, or --
    when ``required`` -- by silence of the e-stop node longer than ``timeout_s``.  Fail safe and
    thread-safe; latching is the safety layer's business."""

    def __init__(self, timeout_s: float | None = None, required: bool = False):
        self.timeout_s = timeout_s
        self.required = required
        self._pressed: str | None = None
        self._last_frame: float | None = None
        self._lock = threading.Lock()

    def press(self, reason: str = "pressed") -> None:
        with self._lock:
            if self._pressed is None:
                self._pressed = reason

    def release(self) -> None:
        with self._lock:
            self._pressed = None

    def on_frame(self, data: bytes, now_s: float) -> None:
        with self._lock:
            self._last_frame = now_s
        if len(data) == 0 or data[0] != 0:
            self.press("e-stop button pressed (CAN)")

    def arm(self, now_s: float) -> None:
        with self._lock:
            if self._last_frame is None:
                self._last_frame = now_s

    def check(self, now_s: float) -> str | None:
        """Why the e-stop is active, or ``None``."""
        with self._lock:
            if self._pressed is not None:
                return self._pressed
            if self.required and self.timeout_s is not None and self._last_frame is not None:
                age = now_s - self._last_frame
                if age > self.timeout_s:
                    return f"e-stop node silent for {age * 1e3:.0f} ms (timeout {self.timeout_s * 1e3:.0f} ms)"
        return None
