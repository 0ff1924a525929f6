"""Table 2's problem: the FULL coexos model (arm, tissue, girdle) through the plugin, for both tools.

The model is the native engine's (``coexos_id.physics.native.engine``): the scene plus the C
plugin ``coexos.physics``, which reads every force law's parameters from the ``coexos_params``
numeric field.  mujoco.sysid cannot express tissue hysteresis or the shoulder girdle in MJCF, but
it can fit *model fields*: each of its ``Parameter`` modifiers here writes the parameter's slot(s)
of that numeric field, or the MJCF attribute it maps to (a slider's viscous damping is the
joint's ``damping``), into the MjSpec that sysid recompiles per evaluation.
:func:`targets` finds where each fitted name lives by perturbing it (``engine.param_vector``,
``model.build.field_updates``), so nothing here repeats the plugin's layout.

The data: Experiments I and III (as ``tests/test_fit.py``) simulated by the native engine at a
seeded random truth (0.8-1.25 x the defaults of the fitted names), plus Gaussian noise on d1-d3 and
T1-T5.  coexos-id fits them with ``identify.run.run_fit`` -- ``coexos-id fit`` itself, on the
native engine.  mujoco.sysid gets the same data, prepared by the same fit problem
(``identify.problem.build_problem``): the drives' reference (measured angles plus the fixed
feed-forward, :func:`coexos_id.identify.residuals.drive_reference`) as its control signal, the
measured samples and their weights (1/noise, zero in the start transient).  Its residual
(:func:`sysid_residual`, a ``modify_residual`` of its API, needed anyway: the plugin's sensor has
11 values of which the data hold the 5 torques) is the fit's: simulated minus measured d1-d3 and
T1-T5 at the sample times, weighted.  ``tests/test_bench_sysid_problem.py`` holds the two
residuals equal.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from coexos_id.model import build as model_lib
from coexos_id.model import names, params
from coexos_id.physics.native import engine

FITTED_DEVICE = ("sliders.P3.stiffness_n_per_m", "sliders.P3.coulomb_n", "sliders.P3.viscous_n_s_per_m")
FITTED_PARTICIPANT = ("tissue.upper_arm.elastic_n_per_m", "shoulder.l0_m")
FITTED = FITTED_DEVICE + FITTED_PARTICIPANT
EXPERIMENTS = ("I", "III")
NOISE_D_M, NOISE_T_NM = 2e-4, 0.05
TRUTH_SEED, NOISE_SEED = 20261213, 7
# model.build.field_updates' fields -> MjSpec (element kind, attribute)
SPEC_ATTRIBUTES = {"body_pos": ("body", "pos"), "body_ipos": ("body", "ipos"), "body_mass": ("body", "mass"),
                   "body_inertia": ("body", "inertia"), "site_pos": ("site", "pos"),
                   "dof_armature": ("joint", "armature"), "dof_damping": ("joint", "damping")}
D_SENSORS = tuple(f"d{i}_{j}" for i, j in zip((1, 2, 3), names.SLIDERS[:3]))   # jointpos of P1-P3


def truth_params(seed: int = TRUTH_SEED) -> params.Params:
    """The defaults with each fitted name scaled by a seeded U(0.8, 1.25) (``tests/test_fit.py``'s draw)."""
    rng = np.random.default_rng(seed)
    flat = params.to_flat(params.default_params())
    for n in FITTED:
        flat[n] *= rng.uniform(0.8, 1.25)
    return params.from_flat(flat)


def fit_config(max_iter: int, tolerance: float):
    """The recipe of coexos-id's fit: the fitted names, no delays, no sensor offsets (the data have none,
    and mujoco.sysid's residual has no such nuisance), the data's noise, native engine, central
    differences; otherwise the defaults (intervals: "hac", the Newey-West sandwich)."""
    from coexos_id.identify.config import FitConfig
    return FitConfig(device=FITTED_DEVICE, participant=FITTED_PARTICIPANT, fit_offsets=False, torque_offsets=False,
                     max_iterations=max_iter, tolerance=tolerance, displacement_noise_m=NOISE_D_M,
                     torque_noise_nm=NOISE_T_NM, timestep_s=0.001, substeps=10, backend="native",
                     jacobian="fd", reweight_channels=False)


def simulate_trials(sim, truth: params.Params, seed: int = NOISE_SEED, seconds: float | None = None):
    """Experiments I and III at ``truth`` on the native engine (one ``rollout_lanes`` call) + noise -> RawTrials.

    ``seconds``: cut each trial (default: whole, 4.2 s at 60 deg/s with 0.2 s settle and 0.3 s holds).
    """
    from coexos_id.experiments import protocol
    from coexos_id.experiments import simulate as experiments
    from coexos_id.identify.prepare import RawTrial
    from coexos_id.physics import backend
    from coexos_id.physics.forces import default_sim_config
    specs = [protocol.experiment(e, speed_deg_s=60.0, settle_s=0.2, hold_s=0.3) for e in EXPERIMENTS]
    refs = [protocol.reference(s, sim.dt)[:2] for s in specs]
    if seconds is not None:
        n = round(seconds / sim.dt) // sim.substeps * sim.substeps
        refs = [(q[:n], qd[:n]) for q, qd in refs]
    trajs = backend.rollout_lanes(sim, [truth] * len(specs), [s.condition() for s in specs],
                                  [q for q, _ in refs], [qd for _, qd in refs], default_sim_config())
    rng = np.random.default_rng(seed)
    out = []
    for e, spec, traj in zip(EXPERIMENTS, specs, trajs):
        cols = experiments.trial_columns(sim, traj)
        for c in ("d1_m", "d2_m", "d3_m"):
            cols[c] = cols[c] + rng.normal(0, NOISE_D_M, cols[c].shape)
        for j in range(1, 6):
            cols[f"torque_R{j}_nm"] = cols[f"torque_R{j}_nm"] + rng.normal(0, NOISE_T_NM, cols["time_s"].shape)
        cond = spec.condition()
        out.append(RawTrial(e, "p01", cols, np.asarray(cond.lock), np.asarray(cond.strapped), e))
    return out


@dataclasses.dataclass(frozen=True)
class Target:
    """Where one flat parameter lives in a native model: ``coexos_params`` slots and/or MJCF attributes."""
    name: str
    slots: tuple[int, ...]                  # entries of the numeric field that equal the value
    attributes: tuple[tuple[str, str], ...]  # (model field of ``field_updates``, element name)


def targets(fitted, p: params.Params, cond, cfg, sex: str = "male") -> list[Target]:
    """Each fitted name's :class:`Target`, found by moving it and seeing what changes; a name whose value
    does not land 1:1 in slots or joint attributes (geometry, masses) is refused."""
    v0 = engine.param_vector(p, cond, cfg)
    f0 = model_lib.field_updates(p, sex, np)
    out = []
    for n in fitted:
        x = float(params.to_flat(p)[n]) * 1.1 + 1e-3
        p1 = params.with_values(p, (n,), np.array([x]), np)
        v1 = engine.param_vector(p1, cond, cfg)
        f1 = model_lib.field_updates(p1, sex, np)
        slots = tuple(int(i) for i in np.flatnonzero(v1 != v0))
        attrs = tuple((f, e) for (f, e, a), (_, _, b) in zip(f0, f1) if not np.array_equal(a, b))
        ok = (slots or attrs) and np.allclose(v1[list(slots)], x) and all(
            f in ("dof_damping", "dof_armature") and np.isclose(float(b), x)
            for (f, e, _), (_, _, b) in zip(f0, f1) if (f, e) in attrs)
        if not ok:
            raise ValueError(f"{n}: not a plain slot of {engine.PARAMS_FIELD} or joint attribute "
                             f"(slots {slots}, fields {attrs})")
        out.append(Target(n, slots, attrs))
    return out


def write_target(spec: mujoco.MjSpec, target: Target, value: float) -> None:
    """mujoco.sysid's modifier: write ``value`` into the MjSpec where ``target`` says."""
    if target.slots:
        num = spec.numeric(engine.PARAMS_FIELD)
        data = np.array(num.data, float)
        data[list(target.slots)] = value
        num.data = data.tolist()
    for field, element in target.attributes:
        jnt = spec.joint(element)
        if field == "dof_damping":         # MjsJoint.damping is a 3-vector; the linear term first
            jnt.damping = [float(value), *list(jnt.damping)[1:]]
        else:
            jnt.armature = float(value)


def sysid_spec(p: params.Params, cond, cfg, dt: float, side: str = "right", sex: str = "male") -> mujoco.MjSpec:
    """The native model as an MjSpec with ``p``, ``cond`` and ``cfg`` written in (as ``models/scene_native.xml``,
    at full precision: it compiles to ``engine.write_native_params``' model to 1e-15), plus jointpos sensors
    of P1-P3 (d1-d3): what mujoco.sysid compiles."""
    spec = model_lib.load_spec(side)
    for field, element, value in model_lib.field_updates(p, sex, np):   # as export_mjcf, without its
        kind, attr = SPEC_ATTRIBUTES[field]                              # 6-digit MJCF text
        obj = getattr(spec, kind)(element)
        value = np.asarray(value, dtype=float)
        if side == "left" and field in ("body_pos", "body_ipos", "site_pos"):
            value = value * np.array([-1.0, 1.0, 1.0])
        if attr == "damping":        # MjsJoint.damping is a 3-vector; the linear term first
            value = np.concatenate([[value], list(obj.damping)[1:]])
        setattr(obj, attr, value if value.ndim else float(value))
    engine.native_spec(base=spec)
    spec.option.timestep = dt
    for s, j in zip(D_SENSORS, names.SLIDERS[:3]):
        spec.add_sensor(name=s, type=mujoco.mjtSensor.mjSENS_JOINTPOS, objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=j)
    m = spec.compile()
    spec.numeric(engine.LAYOUT_FIELD).data = engine.layout_vector(m).tolist()
    spec.numeric(engine.PARAMS_FIELD).data = engine.param_vector(p, cond, cfg).tolist()
    return spec


@dataclasses.dataclass(frozen=True)
class SysidTrial:
    """One trial as mujoco.sysid sees it: spec, initial state, controls, measured samples and weights."""
    name: str
    spec: mujoco.MjSpec
    initial_state: np.ndarray
    ctrl_time_s: np.ndarray       # (T + 1,)
    ctrl: np.ndarray              # (T + 1, 10): [q_ref, qd_ref]; sysid applies the first T
    t_meas: np.ndarray            # (M,)
    d_meas: np.ndarray            # (M, 3)
    t2_meas: np.ndarray           # (M, 5)
    d_weight: np.ndarray          # (M, 3)
    t_weight: np.ndarray          # (M, 5)
    log_every: int                # simulation steps per simulated sample of the fit (its ``substeps``)


def sysid_trials(pb, x0: np.ndarray) -> list[SysidTrial]:
    """The fit problem ``pb``'s trials (``FitProblem.batch``) for mujoco.sysid, its model at the physical
    values ``x0`` of the fitted names (per trial: its fixed parameters, its condition)."""
    import jax

    from coexos_id.identify import residuals
    sim, out = pb.sim, []
    pre = residuals.trial_prelude(sim, pb.layout)
    for i, raw in enumerate(pb.trials):
        tr = jax.tree.map(lambda a, i=i: np.asarray(a[i]), pb.batch)
        x = x0[pb.layout.trial_columns(i)]
        base = params.with_values(tr.base, pb.layout.trial_names(), x, np)
        q, qd = pre.reference(x, base, tr, np)
        spec = sysid_spec(base, tr.cond, pb.sim_config, sim.dt, sim.side, sim.sex)
        z0 = engine.initial_state(spec.compile(), sim.initial_qpos(q[0], np))
        ctrl = engine.controls(q, qd)
        ctrl = np.concatenate([ctrl, ctrl[-1:]])
        out.append(SysidTrial(raw.trial_id, spec, z0, np.arange(ctrl.shape[0]) * sim.dt, ctrl, tr.t_meas,
                              tr.d_meas, tr.t2_meas, tr.d_weight, tr.t_weight, sim.substeps))
    return out


def sensor_columns(m: mujoco.MjModel) -> list[int]:
    """Where d1-d3, then T1-T5 sit in the sysid model's ``sensordata``."""
    torque, _ = engine.sensor_slices(m)
    return [int(m.sensor(s).adr[0]) for s in D_SENSORS] + list(range(torque.start, torque.stop))


def measured_columns(m: mujoco.MjModel, trial: SysidTrial) -> np.ndarray:
    """The measured samples in the model's sensor layout (M, nsensordata); the tissue forces (not measured) 0."""
    out = np.zeros((trial.t_meas.size, m.nsensordata))
    out[:, sensor_columns(m)] = np.concatenate([trial.d_meas, trial.t2_meas], axis=1)
    return out


def sysid_residual(m: mujoco.MjModel, trial: SysidTrial, sensor_time_s: np.ndarray, sensordata: np.ndarray):
    """The fit's weighted residual of one rollout: simulated minus measured d1-d3, then T1-T5 ((M*8,), each
    block row-major as ``TrialPrelude.measurement_residual``).

    mujoco.rollout labels sensor row k with the state time after step k, but MuJoCo computed it during
    step k from the state at its start (time k dt), where the fit samples it: hence ``- dt``.  Like the
    fit (``engine.trajectory_from``), the simulation is sampled every ``log_every`` steps and linearly
    interpolated between those samples, held after the last one.
    """
    every = trial.log_every
    t = np.asarray(sensor_time_s, float)[::every] - float(m.opt.timestep)
    sensordata = np.asarray(sensordata)[::every]
    cols = sensor_columns(m)
    # the fit's interpolation (residuals._interp): uniform grid, held from 1e-6 of a sample before the last
    x = np.clip((trial.t_meas - t[0]) / (t[1] - t[0]), 0.0, t.size - 1.000001)
    i = np.floor(x).astype(int)
    w = (x - i)[:, None]
    sim = sensordata[i][:, cols] * (1 - w) + sensordata[i + 1][:, cols] * w
    r_d = (sim[:, :3] - trial.d_meas) * trial.d_weight
    r_t = (sim[:, 3:] - trial.t2_meas) * trial.t_weight
    return np.concatenate([r_d.ravel(), r_t.ravel()]), sim
