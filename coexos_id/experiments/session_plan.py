"""A session plan: trials of the exoskeleton's own movements, as a file the whole tool reads.

A session is a sequence of trials; each trial has one condition (which passive joints are locked,
which cuffs strapped: changing them needs the operator, so it happens between trials) and starts
at rest at its ``start`` pose, holds there for ``settle_s``, then makes its moves.  A move takes
every joint it names from where it is to its target together, on one minimum-jerk profile (the
paper's shape, ``protocol``), at the mean speed ``speed_deg_s`` of the joint that travels
farthest, then holds for ``hold_s``.  Poses are in the task's angles::

    plane_deg      R1, plane of elevation
    elevation_deg  R2, elevation phi (0 = arm hanging)
    rotation_deg   R3, humeral rotation
    elbow_deg      alpha (180 = extended): R4 = 180 deg - alpha
    pronation_deg  R5, forearm pronation

The file (``coexos-id design`` writes it; ``simulate --session``, ``control --session`` read it)::

    [session]
    name = "designed"
    [[trial]]
    id = "S01"
    locked = ["P1", "P2"]
    strapped = ["upper_arm"]
    start = {plane_deg = 90.0, elbow_deg = 180.0}
    settle_s = 1.0
    [[trial.move]]
    elevation_deg = 45.0
    speed_deg_s = 30.0
    hold_s = 0.5

A paper trial is a session trial too (:func:`from_spec`), so "the paper's protocol cut to the
same duration" is a session (:func:`paper_protocol`).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from coexos_id import fileio
from coexos_id.experiments import protocol
from coexos_id.model import names
from coexos_id.physics.forces import Condition

FORMAT = "coexos-id session"
EXPERIMENT = "designed"           # the manifest's experiment label of a designed trial
POSE_KEYS = ("plane_deg", "elevation_deg", "rotation_deg", "elbow_deg", "pronation_deg")
# What a pose may ask, in the task's angles (the device profile's limits are checked by the
# controller: control/task_check.py).
POSE_RANGE_DEG = {"plane_deg": (-30.0, 135.0), "elevation_deg": (0.0, 150.0), "rotation_deg": (-80.0, 80.0),
                  "elbow_deg": (30.0, 180.0), "pronation_deg": (-80.0, 80.0)}
SPEED_RANGE_DEG_S = (1.0, 90.0)
MAX_TRIAL_S = 600.0


class SessionError(ValueError):
    """A session file that cannot be used; the message names the file, trial, move and field."""


@dataclasses.dataclass(frozen=True)
class Pose:
    plane_deg: float = 90.0
    elevation_deg: float = 0.0
    rotation_deg: float = 0.0
    elbow_deg: float = 180.0
    pronation_deg: float = 0.0

    def joints_rad(self) -> np.ndarray:
        """R1-R5 [rad]."""
        return np.radians([self.plane_deg, self.elevation_deg, self.rotation_deg, 180.0 - self.elbow_deg,
                           self.pronation_deg])


@dataclasses.dataclass(frozen=True)
class Move:
    """Go to ``to`` (the keys it names; the others stay), at ``speed_deg_s``, then hold ``hold_s``."""
    to: tuple[tuple[str, float], ...]
    speed_deg_s: float = 15.0
    hold_s: float = 0.0

    def target(self, pose: Pose) -> Pose:
        return dataclasses.replace(pose, **dict(self.to))

    def duration_s(self, pose: Pose) -> float:
        """Time of the move itself (without the hold) from ``pose``."""
        end = self.target(pose)
        travel = max(abs(getattr(end, k) - getattr(pose, k)) for k in POSE_KEYS)
        return travel / self.speed_deg_s


@dataclasses.dataclass(frozen=True)
class SessionTrial:
    id: str
    locked: tuple[str, ...] = ()
    strapped: tuple[str, ...] = ("upper_arm",)
    start: Pose = Pose()
    moves: tuple[Move, ...] = ()
    settle_s: float = 1.0
    experiment: str = EXPERIMENT      # the manifest's label (a paper trial keeps its own, I-IV)

    # What the rest of the tool reads of a trial (as of protocol.TrialSpec).
    @property
    def plane_deg(self) -> float:
        return self.start.plane_deg

    @property
    def elbow_deg(self) -> float:
        return self.start.elbow_deg

    def condition(self) -> Condition:
        lock = np.array([1.0 if j in self.locked else 0.0 for j in names.PASSIVE_JOINTS])
        strapped = np.array([1.0 if c in self.strapped else 0.0 for c in names.CUFFS])
        return Condition(lock=lock, strapped=strapped)

    def segments(self) -> list[tuple[float, Pose, Pose]]:
        """``(duration_s, from, to)`` of every piece: the settle, then each move and its hold."""
        out = [(self.settle_s, self.start, self.start)]
        pose = self.start
        for mv in self.moves:
            end = mv.target(pose)
            out.append((mv.duration_s(pose), pose, end))
            if mv.hold_s > 0:
                out.append((mv.hold_s, end, end))
            pose = end
        return out

    @property
    def duration_s(self) -> float:
        return sum(d for d, _, _ in self.segments())

    def reference(self, dt: float):
        """``(q_ref (T, 5) [rad], qd_ref (T, 5) [rad/s], phase (T,))`` at step ``dt``; phase = piece index."""
        qs, qds, phases = [], [], []
        for k, (dur, a, b) in enumerate(self.segments()):
            n = int(round(dur / dt))
            if n == 0:
                continue
            s = np.arange(n) / n
            qa, qb = a.joints_rad(), b.joints_rad()
            qs.append(qa + (qb - qa) * protocol.min_jerk(s)[:, None])
            qds.append((qb - qa) / dur * protocol.min_jerk_rate(s)[:, None])
            phases.append(np.full(n, k))
        return np.concatenate(qs), np.concatenate(qds), np.concatenate(phases)

    def cut(self, duration_s: float) -> SessionTrial:
        """The trial's first ``duration_s``: the moves that fit, then the next one shortened at its own
        speed so that it still ends at rest (a reference the controller can run), or a longer hold."""
        if duration_s <= self.settle_s:
            return dataclasses.replace(self, moves=(), settle_s=duration_s)
        kept, t, pose = [], self.settle_s, self.start
        for mv in self.moves:
            d_move, end = mv.duration_s(pose), mv.target(pose)
            left = duration_s - t
            if d_move + mv.hold_s <= left + 1e-9:
                kept.append(mv)
                t += d_move + mv.hold_s
                pose = end
                continue
            if d_move > left:
                frac = left / d_move
                part = {k: getattr(pose, k) + frac * (getattr(end, k) - getattr(pose, k)) for k in POSE_KEYS}
                kept.append(Move(tuple((k, v) for k, v in part.items() if k in dict(mv.to)), mv.speed_deg_s, 0.0))
            else:
                kept.append(dataclasses.replace(mv, hold_s=left - d_move))
            return dataclasses.replace(self, moves=tuple(kept))
        return dataclasses.replace(self, moves=tuple(kept))


@dataclasses.dataclass(frozen=True)
class Session:
    trials: tuple[SessionTrial, ...]
    name: str = ""
    description: str = ""
    design: dict = dataclasses.field(default_factory=dict)   # how it was designed (coexos-id design)

    @property
    def duration_s(self) -> float:
        return sum(t.duration_s for t in self.trials)

    def trial(self, trial_id: str) -> SessionTrial:
        for t in self.trials:
            if t.id == trial_id:
                return t
        raise SessionError(f"no trial {trial_id!r} in the session (trials: {[t.id for t in self.trials]})")


def from_spec(spec: protocol.TrialSpec, trial_id: str) -> SessionTrial:
    """A paper trial (``protocol.TrialSpec``) as the same movement in a session."""
    start = Pose(plane_deg=spec.plane_deg, elbow_deg=spec.elbow_deg)
    w = spec.speed_deg_s
    moves = (Move((("elevation_deg", spec.phi_start_deg),), w, spec.hold_s),
             Move((("elevation_deg", spec.phi_peak_deg),), w, spec.hold_s / 2),
             Move((("elevation_deg", spec.phi_start_deg),), w, spec.hold_s))
    return SessionTrial(trial_id, spec.locked, spec.strapped, start, moves, spec.settle_s, spec.experiment)


def paper_trials(**kw) -> list[SessionTrial]:
    """The paper's protocol, one trial of each experiment first: I, II (90 deg plane), III, IV locked,
    then IV released and II at the 0 and 45 deg planes (so that any cut of it has every experiment
    that fits: the forearm is strapped from III on)."""
    specs = [("I", protocol.experiment("I", **kw)), ("II_90", protocol.experiment("II", plane_deg=90.0, **kw)),
             ("III", protocol.experiment("III", **kw)), ("IV_locked", protocol.experiment("IV", released=False, **kw)),
             ("IV_released", protocol.experiment("IV", released=True, **kw))]
    specs += [(f"II_{int(a)}", protocol.experiment("II", plane_deg=a, **kw)) for a in (0.0, 45.0)]
    return [from_spec(s, tid) for tid, s in specs]


def paper_protocol(budget_s: float, **kw) -> Session:
    """The paper's protocol cut to ``budget_s`` of trial time: its trials in order, the last one cut."""
    out, left = [], budget_s
    for tr in paper_trials(**kw):
        if left <= 1e-9:
            break
        t = tr if tr.duration_s <= left + 1e-9 else tr.cut(left)
        out.append(t)
        left -= t.duration_s
    return Session(tuple(out), name=f"paper protocol, first {budget_s:g} s")


# ---------------------------------------------------------------------------
# The file

def load_session(path: str | Path) -> Session:
    """Read and check a session file; every problem at once, naming the trial, move and field."""
    doc = fileio.read_toml(path, "session file", SessionError)
    return parse_session(doc, str(path))


def parse_session(doc: dict, where: str) -> Session:
    problems: list[str] = []
    extra = sorted(set(doc) - {"session", "trial"})
    if extra:
        problems.append(f"unknown top-level table(s) {extra}; a session has [session] and [[trial]]")
    head = doc.get("session", {})
    if not isinstance(head, dict):
        problems.append("[session] must be a table")
        head = {}
    bad = sorted(set(head) - {"name", "description", "format", "design"})
    if bad:
        problems.append(f"[session] unknown key(s) {bad}; known: description, design, format, name")
    raw = doc.get("trial")
    if not isinstance(raw, list) or not raw:
        problems.append("no [[trial]]: a session needs at least one trial")
        raw = []
    trials = []
    for k, entry in enumerate(raw):
        t = _parse_trial(entry, k, problems)
        if t is not None:
            trials.append(t)
    ids = [t.id for t in trials]
    for dup in sorted({i for i in ids if ids.count(i) > 1}):
        problems.append(f"trial id {dup!r} appears {ids.count(dup)} times")
    if problems:
        raise SessionError(f"{where}: " + "\n  ".join([f"{len(problems)} problem(s):"] + problems))
    design = head.get("design", {})
    return Session(tuple(trials), str(head.get("name", "")), str(head.get("description", "")),
                   design if isinstance(design, dict) else {})


def _number(v, what: str, lo: float, hi: float, problems: list[str]) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        problems.append(f"{what} = {v!r}: expected a finite number")
        return None
    if not lo <= v <= hi:
        problems.append(f"{what} = {v:g} is outside {lo:g}-{hi:g}")
        return None
    return float(v)


def _pose_values(table, where: str, problems: list[str]) -> dict[str, float]:
    out = {}
    for key in POSE_KEYS:
        if key in table:
            v = _number(table[key], f"{where}.{key}", *POSE_RANGE_DEG[key], problems)
            if v is not None:
                out[key] = v
    return out


def _names(entry: dict, key: str, allowed: tuple[str, ...], where: str, default, problems: list[str]):
    v = entry.get(key, list(default))
    if not isinstance(v, list) or any(x not in allowed for x in v) or len(set(v)) != len(v):
        problems.append(f"{where}.{key} = {v!r}: give a list of names from {list(allowed)}, each once")
        return tuple(default)
    return tuple(x for x in allowed if x in v)


def _parse_trial(entry, k: int, problems: list[str]) -> SessionTrial | None:
    where = f"trial[{k}]"
    if not isinstance(entry, dict):
        problems.append(f"{where}: expected a table ([[trial]])")
        return None
    tid = entry.get("id")
    if not isinstance(tid, str) or not tid or not all(c.isalnum() or c in "_-." for c in tid) or len(tid) > 64:
        problems.append(f"{where}.id = {tid!r}: give a short name of letters, digits, '_', '-', '.'")
        return None
    where = f"trial {tid}"
    known = {"id", "locked", "strapped", "start", "settle_s", "move", "experiment"}
    if extra := sorted(set(entry) - known):
        problems.append(f"{where}: unknown key(s) {extra}; known: {sorted(known)}")
    n0 = len(problems)
    locked = _names(entry, "locked", names.PASSIVE_JOINTS, where, (), problems)
    strapped = _names(entry, "strapped", names.CUFFS, where, ("upper_arm",), problems)
    start_t = entry.get("start", {})
    if not isinstance(start_t, dict) or (bad := sorted(set(start_t) - set(POSE_KEYS))):
        problems.append(f"{where}.start: a table of {list(POSE_KEYS)}"
                        + (f"; unknown key(s) {bad}" if isinstance(start_t, dict) else ""))
        start_t = {}
    start = Pose(**_pose_values(start_t, f"{where}.start", problems))
    settle = _number(entry.get("settle_s", 1.0), f"{where}.settle_s", 0.0, 60.0, problems)
    experiment = entry.get("experiment", EXPERIMENT)
    if experiment not in (EXPERIMENT, *protocol.EXPERIMENTS):
        problems.append(f"{where}.experiment = {experiment!r}: one of {[EXPERIMENT, *protocol.EXPERIMENTS]}")
    moves = []
    raw = entry.get("move", [])
    if not isinstance(raw, list):
        problems.append(f"{where}.move: give [[trial.move]] tables")
        raw = []
    for j, m in enumerate(raw):
        mw = f"{where} move {j + 1}"
        if not isinstance(m, dict):
            problems.append(f"{mw}: expected a table")
            continue
        if extra := sorted(set(m) - set(POSE_KEYS) - {"speed_deg_s", "hold_s"}):
            problems.append(f"{mw}: unknown key(s) {extra}; a move names targets {list(POSE_KEYS)}, "
                            "speed_deg_s and hold_s")
        to = _pose_values(m, mw, problems)
        speed = _number(m.get("speed_deg_s", 15.0), f"{mw}.speed_deg_s", *SPEED_RANGE_DEG_S, problems)
        hold = _number(m.get("hold_s", 0.0), f"{mw}.hold_s", 0.0, 60.0, problems)
        if speed is not None and hold is not None:
            moves.append(Move(tuple(to.items()), speed, hold))
    if len(problems) > n0:
        return None
    trial = SessionTrial(tid, locked, strapped, start, tuple(moves), settle, experiment)
    if trial.duration_s > MAX_TRIAL_S:
        problems.append(f"{where}: {trial.duration_s:.0f} s is longer than {MAX_TRIAL_S:.0f} s; split it")
        return None
    if trial.duration_s <= 0:
        problems.append(f"{where}: has no duration (no settle, no moves)")
        return None
    return trial


def session_document(session: Session) -> dict:
    """The session as the TOML document :func:`load_session` reads."""
    head = {"format": FORMAT, "name": session.name}
    if session.description:
        head["description"] = session.description
    if session.design:
        head["design"] = session.design
    trials = []
    for t in session.trials:
        entry = {"id": t.id, "locked": list(t.locked), "strapped": list(t.strapped),
                 "start": {k: getattr(t.start, k) for k in POSE_KEYS}, "settle_s": t.settle_s}
        if t.experiment != EXPERIMENT:
            entry["experiment"] = t.experiment
        entry["move"] = [{**dict(m.to), "speed_deg_s": m.speed_deg_s, "hold_s": m.hold_s} for m in t.moves]
        trials.append(entry)
    return {"session": head, "trial": trials}


def write_session(path: str | Path, session: Session) -> Path:
    """Write the session file atomically (nothing is replaced unless the whole file was written)."""
    import tomli_w
    doc = session_document(session)
    if bad := fileio.non_finite_fields(doc):
        raise SessionError(f"{path}: not written: non-finite values at {bad}")
    text = tomli_w.dumps(doc)
    parse_session(fileio.parse_toml(text, str(path), SessionError), str(path))   # what we write, we read
    return fileio.write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), suffix=".toml")
