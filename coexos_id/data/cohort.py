"""Synthetic cohorts: the paper's protocol for N participants with known true parameters.

``simulate_cohort(config, out)`` writes ``out/dataset/`` (a dataset in the
``datasets/README.md`` schema) and, apart from it, ``out/truth.json`` with the
parameters the data were made with, so a fit can be scored against them.

Who is drawn (the device, the participants, their spreads and measurement errors) is
``coexos_id.data.population``; this module runs the protocol on them and writes the files.

Randomness: one ``numpy.random.SeedSequence(seed, spawn_key=...)`` per
purpose -- ``(0,)`` the device, ``(1, k, 0)`` participant ``k``'s body and
tissue, ``(1, k, 1 + j)`` the sensors of its trial ``j``.  Participant ``k`` is
therefore the same person whatever the cohort size, and the same seed gives
the same bytes on the same engine (``backend``: native, or MJX on the same JAX backend and batching
mode -- XLA programs for CPU and GPU round differently; the engines agree to about 1e-9).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np

from coexos_id import fileio
from coexos_id.data import trialio
from coexos_id.data.datasets import validate
from coexos_id.data.manifest import write_manifest
from coexos_id.data.population import (
    DrawnParticipant,
    MeasurementError,
    draw_device,
    draw_participant,
    participant_id,
    rng_for,
)
from coexos_id.data.schema import (
    PROTOCOL_FIELDS,
    Manifest,
    StreamInfo,
    TrialInfo,
)
from coexos_id.experiments import protocol, sensors
from coexos_id.model import names

TRUTH = "truth.json"
DATASET_DIR = "dataset"
TRUTH_FORMAT = "coexos-id/cohort-truth"
TRUTH_VERSION = 1
SOURCE = "coexos-id simulate-cohort"
LOG_DT_S = 1e-3                  # the simulation logs every 1 ms; the sensor models sample that log


# ---------------------------------------------------------------------------
# Protocol

@dataclasses.dataclass(frozen=True)
class TrialPlan:
    """One trial of the protocol: ``protocol.experiment(experiment, **kwargs)``."""
    suffix: str
    experiment: str
    plane_deg: float | None = None
    elbow_deg: float | None = None
    released: bool | None = None
    strapped: tuple[str, ...] | None = None


# Paper §4: I at 90 deg; II at 0, 45, 90 deg; III at 90 deg for several elbow
# angles (the paper does not list them: 150, 120, 90 deg here); IV unloaded,
# locked and released at 90 deg, alpha = 180 deg.
PAPER_PROTOCOL = (
    TrialPlan("I_p90", "I", plane_deg=90.0),
    TrialPlan("II_p0", "II", plane_deg=0.0),
    TrialPlan("II_p45", "II", plane_deg=45.0),
    TrialPlan("II_p90", "II", plane_deg=90.0),
    TrialPlan("III_a150", "III", elbow_deg=150.0),
    TrialPlan("III_a120", "III", elbow_deg=120.0),
    TrialPlan("III_a90", "III", elbow_deg=90.0),
    TrialPlan("IV_unloaded", "IV", strapped=()),
    TrialPlan("IV_locked", "IV", released=False),
    TrialPlan("IV_released", "IV", released=True),
)
PROTOCOLS = {"paper": PAPER_PROTOCOL,
             "short": (PAPER_PROTOCOL[0], PAPER_PROTOCOL[3], PAPER_PROTOCOL[5], *PAPER_PROTOCOL[7:])}


@dataclasses.dataclass(frozen=True)
class CohortConfig:
    participants: int = 3
    seed: int = 0
    sample_rate_hz: float = 100.0
    protocol: tuple[TrialPlan, ...] = PAPER_PROTOCOL
    speed_deg_s: float = 30.0       # mean elevation speed; the paper's is not stated (protocol.py: 15)
    settle_s: float = 0.5
    hold_s: float = 0.5
    phi_peak_deg: float = 120.0
    female_fraction: float = 0.0    # the paper's cohort: 177 cm / 72 kg mean, sex not reported
    side: str = "right"             # the paper strapped the right arm of every participant
    # The simulation's step (1 ms divided by a whole number; it logs at 1 kHz whatever the step).  0.25 ms: at 1 ms
    # the drives' torque where a ramp starts or stops is up to 2.5 sigma of the torque noise off the converged
    # value (datasets/README.md, "Simulation").  The truth should be finer than a fit's step; the cohort recipe
    # (fit/default.toml) is at 0.25 ms too since session 20: give 0.000125 to test it as real data would.
    timestep_s: float = 0.00025
    sensors: sensors.SensorModel = sensors.SensorModel()
    measurement: MeasurementError = MeasurementError()
    name: str = "synthetic cohort"

    def __post_init__(self):
        if not 1 <= self.participants <= 999:
            raise ValueError(f"participants = {self.participants}: give 1-999")
        if self.seed < 0:
            raise ValueError(f"seed = {self.seed} must be >= 0")
        if not 1.0 <= self.sample_rate_hz <= 1000.0:
            raise ValueError(f"sample_rate_hz = {self.sample_rate_hz}: the simulation logs at 1 kHz; give 1-1000 Hz")
        if not 0.0 <= self.female_fraction <= 1.0:
            raise ValueError("female_fraction must be in [0, 1]")
        if self.side not in names.SIDES:
            raise ValueError(f"side must be one of {names.SIDES}")
        if not self.protocol:
            raise ValueError("the protocol has no trials")
        check_timestep(self.timestep_s)

    @property
    def substeps(self) -> int:
        return log_substeps(self.timestep_s)

    def spec(self, plan: TrialPlan) -> protocol.TrialSpec:
        kw = {k: v for k, v in (("plane_deg", plan.plane_deg), ("elbow_deg", plan.elbow_deg),
                                ("released", plan.released)) if v is not None}
        if plan.strapped is not None:
            kw["strapped"] = plan.strapped
        return protocol.experiment(plan.experiment, speed_deg_s=self.speed_deg_s, settle_s=self.settle_s,
                                   hold_s=self.hold_s, phi_peak_deg=self.phi_peak_deg, **kw)

    def describe(self) -> dict:
        return {"participants": self.participants, "seed": self.seed, "sample_rate_hz": self.sample_rate_hz,
                "protocol": [dataclasses.asdict(p) for p in self.protocol], "speed_deg_s": self.speed_deg_s,
                "settle_s": self.settle_s, "hold_s": self.hold_s, "phi_peak_deg": self.phi_peak_deg,
                "female_fraction": self.female_fraction, "side": self.side, "timestep_s": self.timestep_s,
                "sensors": dataclasses.asdict(self.sensors), "measurement": dataclasses.asdict(self.measurement)}



# ---------------------------------------------------------------------------
# Simulation

def log_substeps(timestep_s: float) -> int:
    """Simulation steps of ``timestep_s`` per 1 kHz log sample."""
    return max(int(round(LOG_DT_S / timestep_s)), 1)


def check_timestep(timestep_s: float) -> None:
    """A generator's simulation step: 1 ms divided by a whole number, at least 0.1 ms (ValueError)."""
    if not 1e-4 <= timestep_s <= LOG_DT_S or abs(LOG_DT_S / timestep_s - log_substeps(timestep_s)) > 1e-9:
        raise ValueError(f"timestep_s = {timestep_s}: give 1 ms divided by a whole number, at least 0.1 ms "
                         f"(the simulation logs at 1 kHz)")


def _batch_mode(batch: str) -> str:
    if batch != "auto":
        return batch
    import jax
    # Measured (2-core CPU, float64): vmapping 10 MJX rollouts ran ~5x slower than a loop and took
    # ~6 min to compile; on a GPU the batch is what pays.
    return "loop" if jax.default_backend() == "cpu" else "vmap"


def _simulate_group(specs_by_plan, members: list[DrawnParticipant], device: dict[str, float], side: str, sex: str,
                    run: tuple[str, str], progress: Callable[[str], None], emit: Callable,
                    timestep_s: float) -> None:
    """Simulate participants of one (side, sex) at 1 kHz; ``emit(member, plan index, trajectory)`` each trial
    as soon as it is done (trajectories are not kept: 1 kHz logs of a large cohort do not fit in memory).
    ``run``: (backend, MJX batch mode); native runs every participant x trial as a lane of one call."""
    from coexos_id.experiments import simulate as experiments
    from coexos_id.model import params
    plist = [params.from_flat({**device, **m.parameters}) for m in members]
    sim = experiments.simulator(side, sex, log_substeps(timestep_s), timestep_s)
    specs = [spec for _, spec in specs_by_plan]
    for i, j, traj in experiments.trial_rollouts(sim, plist, specs, backend=run[0], batch=run[1],
                                                 progress=progress):
        if not np.isfinite(traj.qpos).all():
            raise FloatingPointError(f"participant {members[i].id}, trial {specs_by_plan[j][0].suffix}: the "
                                     f"simulation diverged with the drawn parameters; try another --seed and "
                                     f"report the seed")
        emit(members[i], j, sim, traj)


@dataclasses.dataclass(frozen=True)
class CohortResult:
    dataset: Path
    truth: Path
    n_trials: int
    seconds: float


def simulate_cohort(cfg: CohortConfig, out: str | os.PathLike, *, overwrite: bool = False, batch: str = "auto",
                    backend: str = "auto", progress: Callable[[str], None] | None = None) -> CohortResult:
    """Draw, simulate, measure and write a cohort: ``out/dataset/`` + ``out/truth.json``.

    ``backend``: ``physics.backend`` (``auto``: native on a CPU); ``batch``: how MJX runs the
    participants of a trial (``loop``, ``vmap``; ``auto``: loop on a CPU).

    Refuses to replace an existing ``out/dataset`` or ``out/truth.json`` unless
    ``overwrite``; everything is written into a temporary folder beside them
    first, validated, and moved into place at the end.  Simulates in the
    precision JAX is configured for (the CLI: float64).
    """
    progress = progress or (lambda s: None)
    out = Path(out)
    targets = (out / DATASET_DIR, out / TRUTH)
    existing = [p for p in targets if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{', '.join(map(str, existing))} exist(s); pass --overwrite to replace")
    if foreign := [str(p) for p in existing if not written_by_cohort(p)]:
        raise FileExistsError(f"{', '.join(foreign)}: not written by {SOURCE} (--overwrite replaces only its own "
                              f"output); nothing was changed -- choose another folder")
    t_start = time.perf_counter()
    device = draw_device(rng_for(cfg.seed, 0))
    members = [draw_participant(rng_for(cfg.seed, 1, k, 0), participant_id(k), cfg) for k in range(cfg.participants)]
    index = {m.id: k for k, m in enumerate(members)}
    specs = [(plan, cfg.spec(plan)) for plan in cfg.protocol]
    from coexos_id.physics import backend as engines
    engine = engines.resolve(backend)
    run = (engine, _batch_mode(batch))
    mode = engine if engine == "native" else f"{engine}, {run[1]}"
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".cohort-"))
    done: dict[tuple[int, int], tuple[TrialInfo, dict]] = {}

    def emit(m: DrawnParticipant, j: int, sim, traj) -> None:
        k = index[m.id]
        plan, spec = specs[j]
        tid = f"{m.id}_{plan.suffix}"
        meas = _measure(sim, traj, cfg, rng_for(cfg.seed, 1, k, 1 + j))
        info = TrialInfo(
            id=tid, participant=m.id, experiment=spec.experiment, plane_deg=spec.plane_deg,
            elbow_deg=spec.elbow_deg, locked=spec.locked, strapped=spec.strapped,
            sample_rate_hz=cfg.sample_rate_hz, file=f"trials/{tid}.parquet",
            protocol=_frozen_dict({f: getattr(spec, f) for f in PROTOCOL_FIELDS}),
            streams=types.MappingProxyType(_streams()))
        trialio.write_trial(tmp / DATASET_DIR / info.file, _columns(meas), _file_meta(info, m, spec, cfg))
        done[(k, j)] = (info, {
            "delays_s": {s: meas.delays_s[s] for s in sensors.STREAMS},
            "torque_bias_nm": dict(zip(names.ACTIVE_JOINTS, map(float, meas.torque_bias_nm))),
            "draw_wire_gain": dict(zip(trialio.DISPLACEMENTS, map(float, meas.draw_wire_gain)))})

    try:
        for sex in sorted({m.sex for m in members}):
            group = [m for m in members if m.sex == sex]
            progress(f"simulating {len(group)} {sex} participant(s) x {len(specs)} trials ({mode}) ...")
            _simulate_group(specs, group, device, cfg.side, sex, run, progress, emit, cfg.timestep_s)
        order = sorted(done)                      # participant, then protocol order
        trials = tuple(done[key][0] for key in order)
        truth_trials = {done[key][0].id: done[key][1] for key in order}
        manifest = Manifest(tuple(m.info for m in members), trials, cfg.name,
                                     f"made by `{SOURCE} --participants {cfg.participants} --seed {cfg.seed}`; "
                                     f"true parameters in ../{TRUTH}")
        write_manifest(tmp / DATASET_DIR, manifest)
        _write_truth(tmp / TRUTH, cfg, device, members, truth_trials)
        problems = validate(tmp / DATASET_DIR)
        if problems:
            raise RuntimeError("the generated dataset does not validate (a bug; please report):\n  "
                               + "\n  ".join(map(str, problems[:20])))
        if overwrite and targets[0].exists():
            shutil.rmtree(targets[0])
        os.replace(tmp / DATASET_DIR, targets[0])
        os.replace(tmp / TRUTH, targets[1])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return CohortResult(targets[0], targets[1], len(trials), time.perf_counter() - t_start)


def _frozen_dict(d: dict):
    return types.MappingProxyType({k: float(v) for k, v in d.items()})


def stream_columns() -> dict[str, tuple[str, ...]]:
    """Which columns of a simulated trial come through which acquisition stream."""
    return {sensors.ENCODER: trialio.ANGLES + tuple(f"ref_{j}_rad" for j in names.ACTIVE_JOINTS),
            sensors.TORQUE: trialio.TORQUES, sensors.DRAW_WIRE: trialio.DISPLACEMENTS}


def _streams() -> dict[str, StreamInfo]:
    """Streams of a simulated trial.  Their delays are not estimated: a simulated trial has no sync
    channel, and the motion-model estimate is not reliable (datasets/README.md, "Time alignment");
    the true delays are in truth.json."""
    return {s: StreamInfo(cols) for s, cols in stream_columns().items()}


def _measure(sim, traj, cfg: CohortConfig, rng: np.random.Generator) -> sensors.Measurement:
    qa = traj.qpos[:, list(sim.idx.active_qpos)]
    d = traj.qpos[:, list(sim.idx.slider_qpos)][:, :3]
    return sensors.measure(traj.time_s, qa, traj.q_ref, traj.torque_sensor_nm, d, cfg.sample_rate_hz, rng,
                           cfg.sensors)


def _columns(m: sensors.Measurement) -> dict[str, np.ndarray]:
    cols = {trialio.TIME: m.time_s}
    for i, j in enumerate(names.ACTIVE_JOINTS):
        cols[f"angle_{j}_rad"] = m.angles_rad[:, i]
        cols[f"torque_{j}_nm"] = m.torques_nm[:, i]
        cols[f"ref_{j}_rad"] = m.ref_rad[:, i]
    for i, c in enumerate(trialio.DISPLACEMENTS):
        cols[c] = m.d_m[:, i]
    return cols


def _file_meta(info: TrialInfo, m: DrawnParticipant, spec: protocol.TrialSpec, cfg: CohortConfig) -> dict:
    return {"trial": info.id, "participant": m.id, "experiment": spec.experiment, "plane_deg": spec.plane_deg,
            "elbow_deg": spec.elbow_deg, "locked": list(spec.locked), "strapped": list(spec.strapped),
            "sample_rate_hz": cfg.sample_rate_hz, "side": m.side, "protocol": dataclasses.asdict(spec),
            "source": SOURCE, "seed": cfg.seed}


def _entries(flat: dict[str, float]) -> dict:
    from coexos_id.model import units
    return {n: {"value": v, "unit": units.unit_of(n)} for n, v in flat.items()}


def _write_truth(path: Path, cfg: CohortConfig, device, members, trials) -> None:
    doc = {"format": TRUTH_FORMAT, "version": TRUTH_VERSION, "source": SOURCE, "generator": cfg.describe(),
           "device": {"parameters": _entries(device)},
           "participants": {m.id: {"sex": m.sex, "side": m.side, "height_m": m.height_m, "weight_kg": m.weight_kg,
                                   "parameters": _entries(m.parameters)} for m in members},
           "trials": trials}
    fileio.write_json_atomic(path, doc)


def written_by_cohort(path: Path) -> bool:
    """Whether ``path`` (``DIR/dataset`` or ``DIR/truth.json``) is this module's output: the truth file by its
    format, the dataset by its manifest's description ("made by `coexos-id simulate-cohort ...`")."""
    import json
    path = Path(path)
    what, key, want = ((path, "format", TRUTH_FORMAT) if path.name == TRUTH else
                       (path / "manifest.json", "description", f"made by `{SOURCE}"))
    try:
        doc = json.loads(what.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and isinstance(doc.get(key), str) and doc[key].startswith(want)


def load_truth(path: str | os.PathLike) -> dict:
    """Read ``truth.json`` -> ``{participant id: Params}`` (device + participant parameters merged).

    Every participant's set is checked like a parameter file (names, units, bounds).
    """
    from coexos_id.model import paramfile, params
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise params.ParameterError(f"{path}: no such truth file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise params.ParameterError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != TRUTH_FORMAT:
        raise params.ParameterError(f"{path}: not a cohort truth file (format {TRUTH_FORMAT!r})")
    try:
        dev = doc["device"]["parameters"]
        parts = doc["participants"]
        return {pid: paramfile.parse_parameters({**dev, **entry["parameters"]}, f"{path} [{pid}]")
                for pid, entry in parts.items()}
    except (KeyError, TypeError):
        raise params.ParameterError(f'{path}: expected "device": {{"parameters": ...}} and '
                                    f'"participants": {{ID: {{"parameters": ...}}}}') from None


def stderr_progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)
