"""The identification problem both tools solve: a bare-MJCF Co-Exos, its slider parameters, simulated data.

Everything here is plain MuJoCo / NumPy (no JAX, no mujoco.sysid), so the same
model, data, bounds and initial guess reach both solvers.

The bare-MJCF variant (built from ``models/coexos.xml`` with MjSpec edits):

* the exoskeleton alone, P1/P2 and the cuff rotations R_ua/R_fa removed (held
  still, as P1/P2 are in the paper's Experiment I; the cuffs rigid on their
  carriages);
* the arm replaced by payload masses on the cuffs (a share of the upper arm on
  ``ua_cuff``, of the forearm on ``fa_cuff``), so P3 and P4, which slide along
  the segments, are loaded by gravity that changes with elevation and elbow
  angle;
* the sliders' spring, viscous damping and dry friction as MJCF joint
  attributes ``stiffness`` (with ``springref``), ``damping`` and
  ``frictionloss`` -- the only slider physics mujoco.sysid can express;
* R1-R5 driven by MJCF ``position`` actuators (kp, kv = the drive gains of
  ``physics.default_sim_config()``) following the paper-like elevation
  reference of ``coexos_id.experiments.protocol``;
* two ``jointpos`` sensors: the measured d3 (P3) and P4 positions.

Why not the arm: the project's arm is joined to the cuffs by explicit tissue
forces (hysteresis, Maxwell-slip) and carried by an explicit shoulder-girdle
force, neither of which MJCF can express.  A weld/connect equality in their
place would make a different mechanism (a rigid constraint instead of the
compliant strap) that coexos-id's own model does not contain, and without the
girdle force the arm's GH slides would be unsupported.  A payload keeps what
the sliders feel from the arm (its weight along the segment) and is expressed
identically in C MuJoCo and MJX.  P1/P2 are horizontal: without the arm's GH
translation they see only small inertial forces and would be unidentifiable,
so they are held still.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import mujoco.rollout
import numpy as np

from coexos_id.experiments import protocol
from coexos_id.model import names
from coexos_id.model.build import MODELS_DIR
from coexos_id.model.params import default_params
from coexos_id.physics import forces as physics

EXO_XML = MODELS_DIR / "coexos.xml"
HELD_JOINTS = (names.P1, names.P2, names.R_UA, names.R_FA)
FITTED_SLIDERS = (names.P3, names.P4)
ATTRIBUTES = ("stiffness", "damping", "frictionloss")
UNITS = {"stiffness": "n_per_m", "damping": "n_s_per_m", "frictionloss": "n"}
SPRINGREF_M = {names.P3: 0.075, names.P4: 0.0}      # spring rest positions (P3 range 0-0.12 m)
PAYLOAD_KG = {names.UA_CUFF: 0.6, names.FA_CUFF: 0.3}
# The constraint solver (only frictionloss rows) converges in 1-3 Newton iterations;
# capping it is a property of the model, seen identically by C MuJoCo and MJX.
SOLVER_ITERATIONS, SOLVER_LS_ITERATIONS = 4, 8
# 2 ms instead of the package's 1 ms: MJX forward-mode derivatives run at about 100-200 steps/s
# on a 2-core CPU, so the default run would take tens of minutes at 1 ms.  Euler stays stable
# (stiffest drive: R4, kp/armature -> 89 rad/s, 0.18 rad per step).  Same model for both tools.
TIMESTEP_S = 0.002
FRICTIONLOSS_TRUTH_N = {names.P3: 1.5, names.P4: 0.8}
INITIAL_FACTOR = {"stiffness": 1.5, "damping": 0.5, "frictionloss": 2.0}
BOUNDS = {"stiffness": (20.0, 1000.0), "damping": (0.5, 100.0), "frictionloss": (0.05, 10.0)}


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One identified MJCF attribute: name, joint, attribute, truth, initial guess, bounds (SI units)."""
    name: str
    joint: str
    attribute: str
    truth: float
    initial: float
    lo: float
    hi: float


def parameter_specs() -> tuple[ParamSpec, ...]:
    """Stiffness, damping, frictionloss of P3 and P4, in that order.

    Truth: stiffness and viscous damping are the package's default slider values
    (``default_params()``); the dry friction is smaller than the package's
    Coulomb default so that the sliders slip under the payload's weight.
    """
    sl = default_params().device.sliders
    k = dict(zip(names.SLIDERS, np.asarray(sl.stiffness_n_per_m, float)))
    c = dict(zip(names.SLIDERS, np.asarray(sl.viscous_n_s_per_m, float)))
    out = []
    for attr in ATTRIBUTES:
        for j in FITTED_SLIDERS:
            truth = {"stiffness": k[j], "damping": c[j], "frictionloss": FRICTIONLOSS_TRUTH_N[j]}[attr]
            lo, hi = BOUNDS[attr]
            out.append(ParamSpec(f"{j}.{attr}_{UNITS[attr]}", j, attr, float(truth),
                                 float(truth * INITIAL_FACTOR[attr]), lo, hi))
    return tuple(out)


def set_attribute(spec: mujoco.MjSpec, joint: str, attribute: str, value: float) -> None:
    """Write one identified attribute into an MjSpec (stiffness/damping are polynomial 3-vectors in MuJoCo 4)."""
    jnt = spec.joint(joint)
    if attribute in ("stiffness", "damping"):
        setattr(jnt, attribute, [float(value), 0.0, 0.0])
    elif attribute == "frictionloss":
        jnt.frictionloss = float(value)
    else:
        raise ValueError(f"unknown attribute {attribute!r}: one of {ATTRIBUTES}")


def bare_spec(values: dict[str, float] | None = None) -> mujoco.MjSpec:
    """The bare-MJCF variant as an MjSpec, with the identified attributes at ``values`` (default: truth)."""
    spec = mujoco.MjSpec.from_file(str(EXO_XML))
    spec.modelname = "coexos_bare_sysid"
    for j in HELD_JOINTS:
        spec.delete(spec.joint(j))
    spec.option.timestep = TIMESTEP_S
    spec.option.iterations = SOLVER_ITERATIONS
    spec.option.ls_iterations = SOLVER_LS_ITERATIONS
    for body, kg in PAYLOAD_KG.items():
        spec.body(body).mass += kg
    cfg = physics.default_sim_config()
    kp, kv = np.asarray(cfg.kp_nm_per_rad, float), np.asarray(cfg.kd_nm_s_per_rad, float)
    for i, j in enumerate(names.ACTIVE_JOINTS):
        act = spec.add_actuator(name=f"drive_{j}", target=j, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(kp[i]), kv=float(kv[i]))
    for j in FITTED_SLIDERS:
        spec.joint(j).springref = SPRINGREF_M[j]
        spec.add_sensor(name=f"pos_{j}", type=mujoco.mjtSensor.mjSENS_JOINTPOS,
                        objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=j)
    specs = parameter_specs()
    values = {p.name: p.truth for p in specs} if values is None else values
    for p in specs:
        set_attribute(spec, p.joint, p.attribute, values[p.name])
    return spec


@dataclasses.dataclass(frozen=True)
class Trial:
    """One participant's recording; ``ctrl`` and ``sensor`` follow mujoco.sysid's layout.

    ``ctrl`` (T, 5) position targets of R1-R5 at ``time_s`` (T,) [rad]; the
    rollout applies ``ctrl[:-1]``; ``sensor`` (T-1, 2) measured P3, P4 [m] at
    ``sensor_time_s`` (the state times after each step; MuJoCo's sensors there
    report the positions at the start of that step).
    """
    name: str
    elbow_deg: float
    speed_deg_s: float
    initial_state: np.ndarray     # mjSTATE_FULLPHYSICS
    qpos0: np.ndarray             # (nq,)
    time_s: np.ndarray
    ctrl: np.ndarray
    sensor_time_s: np.ndarray
    sensor: np.ndarray            # noisy
    sensor_clean: np.ndarray


def participant_motion(i: int, n: int, speed_deg_s: float) -> tuple[float, float]:
    """Elbow angle alpha [deg] and elevation speed [deg/s] of participant ``i`` of ``n``: spread, deterministic."""
    frac = 0.5 if n == 1 else i / (n - 1)
    return 180.0 - 90.0 * frac, speed_deg_s * (0.85 + 0.3 * ((i * 0.618034) % 1.0))


def make_trials(model: mujoco.MjModel, participants: int, horizon_s: float, speed_deg_s: float,
                noise_m: float, seed: int, nthread: int | None = None) -> list[Trial]:
    """Simulate every participant's paper-like elevation trial with C MuJoCo (``mujoco.rollout``) + sensor noise.

    Each trial: experiment III's profile (settle, ramp to 45 deg, hold, 45 -> 120 deg,
    hold, descent, hold) at the participant's elbow angle and speed, cut or held to
    ``horizon_s``; sliders start at rest at their spring rest position.
    """
    if participants < 1:
        raise ValueError(f"--participants must be >= 1, got {participants}")
    dt = model.opt.timestep
    n_steps = round(horizon_s / dt) + 1
    if n_steps < 10:
        raise ValueError(f"--horizon-s {horizon_s} is shorter than 10 time steps of {dt} s")
    act_q = np.array([model.jnt_qposadr[model.joint(j).id] for j in names.ACTIVE_JOINTS])
    rng = np.random.default_rng(seed)
    trials, states, ctrls = [], [], []
    for i in range(participants):
        elbow, speed = participant_motion(i, participants, speed_deg_s)
        spec = protocol.experiment("III", elbow_deg=elbow, speed_deg_s=speed, hold_s=0.5, settle_s=0.5)
        q_ref, _, _ = protocol.reference(spec, dt)
        if q_ref.shape[0] >= n_steps:
            q_ref = q_ref[:n_steps]
        else:
            q_ref = np.concatenate([q_ref, np.repeat(q_ref[-1:], n_steps - q_ref.shape[0], axis=0)])
        data = mujoco.MjData(model)
        data.qpos[act_q] = q_ref[0]
        for j in FITTED_SLIDERS:
            data.qpos[model.jnt_qposadr[model.joint(j).id]] = SPRINGREF_M[j]
        state0 = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
        mujoco.mj_getState(model, data, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        states.append(state0)
        ctrls.append(q_ref)
        trials.append((f"participant_{i + 1:02d}", elbow, speed, state0, data.qpos.copy(), q_ref))
    datas = [mujoco.MjData(model) for _ in range(nthread or 1)]
    state, sens = mujoco.rollout.rollout(model, datas, np.stack(states), np.stack(ctrls)[:, :-1])
    out = []
    for k, (name, elbow, speed, state0, qpos0, q_ref) in enumerate(trials):
        clean = np.array(sens[k])
        out.append(Trial(name=name, elbow_deg=elbow, speed_deg_s=speed, initial_state=state0, qpos0=qpos0,
                         time_s=np.arange(n_steps) * dt, ctrl=q_ref, sensor_time_s=np.array(state[k][:, 0]),
                         sensor=clean + noise_m * rng.standard_normal(clean.shape), sensor_clean=clean))
    return out


def channel_weights(trial: Trial) -> np.ndarray:
    """mujoco.sysid's default residual scaling of each sensor column: ``sqrt(2) / ||measured||`` (2,)."""
    return math.sqrt(2.0) / np.linalg.norm(trial.sensor, axis=0)
