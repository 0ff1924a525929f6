"""The native engine: the model's physics as the C plugin ``coexos.physics`` run by C MuJoCo.

``coexos_plugin.c`` computes every force of :func:`coexos_id.physics.forces.generalized_forces`
inside ``mj_step`` (passive stage), keeps the tissue's Maxwell-slip state as plugin state and
writes the torque sensors and tissue forces into ``sensordata``; so a plain ``mujoco.rollout`` of
:func:`native_model` runs a whole trial at C speed.  The library is compiled by the install
(``setup.py``, :mod:`.build`) and registered by importing ``coexos_id.physics.native``
(:mod:`.library`).

* :func:`native_model` builds the MjModel: the scene (mirrored for a left arm) plus the plugin
  instance, two ``<custom><numeric>`` fields (``coexos_params``: every parameter,
  ``coexos_layout``: the ids the plugin reads), ten zero-gain ``general`` actuators whose controls
  are the references (``ctrl = [q_ref (5), qd_ref (5)]`` of R1-R5) and one plugin sensor of
  11 values (torque sensors R1-R5, then the tissue force per cuff in its frame; :func:`sensor_slices`).
* :func:`write_native_params` is the one function that writes a parameter set, condition and
  simulation config into such a model, in place and without recompiling (the MJCF-level fields of
  :func:`coexos_id.model.build.field_updates` plus the numeric block).
* :func:`rollout_batch` runs many (model, trial) lanes on threads through ``mujoco.rollout``;
  ``physics.backend.rollout_lanes`` is the counterpart of ``Simulator.rollout`` built on it.

Thread safety: the plugin never writes the model (the implicit friction slope goes onto the
per-``MjData`` inertia diagonal of the step, see the C file), so one model may be shared by any
number of rollout threads; distinct parameter sets need distinct models (``mujoco.rollout``
takes one per lane).
"""

from __future__ import annotations

import ctypes
import functools
import os

import mujoco
import numpy as np

from coexos_id.model import build as model_lib
from coexos_id.model import names
from coexos_id.model.params import HYSTERESIS_THRESHOLDS_M, Params
from coexos_id.physics.forces import Condition, SimConfig
from coexos_id.physics.native import library

PLUGIN_NAME = library.PLUGIN_NAME
INSTANCE_NAME = "coexos"
PARAMS_FIELD = "coexos_params"
LAYOUT_FIELD = "coexos_layout"
SENSOR_NAME = "coexos_sensors"


# ---------------------------------------------------------------------------
# The library (compiled by the install, registered by importing coexos_id.physics.native)

def load() -> ctypes.CDLL:
    """The registered plugin library's ctypes handle (registers it if not yet done)."""
    return library.register()


@functools.lru_cache(maxsize=None)
def _fields(kind: str) -> dict[str, slice]:
    lib = load()
    count, name, size = (getattr(lib, f"coexos_{kind}_{x}") for x in ("count", "name", "size"))
    out, adr = {}, 0
    for i in range(count()):
        n = size(i)
        out[name(i).decode()] = slice(adr, adr + n)
        adr += n
    return out


def param_layout() -> dict[str, slice]:
    """Where each parameter lives in the ``coexos_params`` numeric field (the C source's order)."""
    return dict(_fields("param"))


def model_layout() -> dict[str, slice]:
    """Where each model id lives in the ``coexos_layout`` numeric field."""
    return dict(_fields("layout"))


def sensor_slices(m: mujoco.MjModel) -> tuple[slice, slice]:
    """Where the plugin's sensor puts the torque readings R1-R5 (5) and the tissue forces (2 x 3) in
    ``sensordata``: after the model's other sensors, at the plugin sensor's address."""
    adr, n = int(m.sensor(SENSOR_NAME).adr[0]), int(load().coexos_nsensor())
    if n != 11 or int(m.sensor(SENSOR_NAME).dim[0]) != n:
        raise ValueError(f"the plugin's sensor has {n} values, the model's {int(m.sensor(SENSOR_NAME).dim[0])}: "
                         "rebuild the model with native_model")
    return slice(adr, adr + 5), slice(adr + 5, adr + 11)


def _size(layout: dict[str, slice]) -> int:
    return max(s.stop for s in layout.values())


# ---------------------------------------------------------------------------
# The model

def native_spec(side: str = "right", base: mujoco.MjSpec | None = None) -> mujoco.MjSpec:
    """The scene with the plugin, its numeric fields, reference actuators and sensor (MjSpec).

    ``base``: the scene to add them to, in place (default: ``model.build.load_spec(side)``).
    """
    load()
    spec = model_lib.load_spec(side) if base is None else base
    spec.activate_plugin(PLUGIN_NAME)         # as MJCF <extension><plugin plugin=...>
    # A diverged step stays NaN (as in MJX) instead of MuJoCo's silent reset to qpos0, so sweeps and
    # fits see the divergence.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    plugin = spec.add_plugin(name=INSTANCE_NAME, plugin_name=PLUGIN_NAME)  # as MJCF <instance>
    spec.add_numeric(name=PARAMS_FIELD, data=np.zeros(_size(param_layout())))
    spec.add_numeric(name=LAYOUT_FIELD, data=np.zeros(_size(model_layout())))
    for prefix in ("q_ref_", "qd_ref_"):
        for j in names.ACTIVE_JOINTS:
            act = spec.add_actuator(name=prefix + j, target=j, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                                    gaintype=mujoco.mjtGain.mjGAIN_FIXED, biastype=mujoco.mjtBias.mjBIAS_NONE,
                                    ctrllimited=mujoco.mjtLimited.mjLIMITED_FALSE)
            act.gainprm[:] = 0.0
            act.biasprm[:] = 0.0
    sensor = spec.add_sensor(name=SENSOR_NAME, type=mujoco.mjtSensor.mjSENS_PLUGIN,
                             needstage=mujoco.mjtStage.mjSTAGE_ACC)
    sensor.plugin.name = plugin.name          # a reference to the instance
    sensor.plugin.active = True
    return spec


def native_model(side: str = "right", timestep: float | None = None) -> mujoco.MjModel:
    """Compile :func:`native_spec`, write the layout ids (parameters: :func:`write_native_params`)."""
    m = native_spec(side).compile()
    if timestep is not None:
        m.opt.timestep = timestep
    _numeric(m, LAYOUT_FIELD)[:] = layout_vector(m)
    return m


def layout_vector(m: mujoco.MjModel) -> np.ndarray:
    """The ``coexos_layout`` numbers of a compiled native model (the ids the plugin reads)."""
    ids = {"ACTIVE_JOINTS": [m.joint(n).id for n in names.ACTIVE_JOINTS],
           "PASSIVE_JOINTS": [m.joint(n).id for n in names.PASSIVE_JOINTS],
           "GH_JOINTS": [m.joint(n).id for n in names.GH_JOINTS],
           "HUMERUS_BODY": [m.body(names.HUMERUS).id],
           "CUFF_SITES": [m.site(s).id for pair in names.CUFF_SITES for s in pair],
           "QREF_ACTUATORS": [m.actuator("q_ref_" + j).id for j in names.ACTIVE_JOINTS],
           "QDREF_ACTUATORS": [m.actuator("qd_ref_" + j).id for j in names.ACTIVE_JOINTS]}
    lay = model_layout()
    out = np.zeros(_size(lay))
    for k, sl in lay.items():
        out[sl] = ids[k]
    return out


def native_model_for(sim) -> mujoco.MjModel:
    """:func:`native_model` matching a ``Simulator`` (side, time step)."""
    return native_model(sim.side, float(sim.mj.opt.timestep))


def _numeric(m: mujoco.MjModel, name: str) -> np.ndarray:
    i = m.numeric(name).id
    adr, n = int(m.numeric_adr[i]), int(m.numeric_size[i])
    return m.numeric_data[adr:adr + n]   # a view: writes go into the model


def param_vector(p: Params, cond: Condition, cfg: SimConfig) -> np.ndarray:
    """The ``coexos_params`` vector of a parameter set, condition and config (float64)."""
    a = lambda x: np.asarray(x, dtype=float).ravel()
    dr, sl, tis, sh = p.device.drives, p.device.sliders, p.participant.tissue, p.participant.shoulder
    values = {
        "KP": cfg.kp_nm_per_rad, "KD": cfg.kd_nm_s_per_rad,
        "DRIVE_COULOMB": dr.coulomb_nm, "DRIVE_STRIBECK": dr.stribeck_nm,
        "DRIVE_VISCOUS": dr.viscous_nm_s_per_rad, "DRIVE_ARMATURE": dr.armature_kg_m2,
        "BALANCE_R2": dr.balance_r2_nm, "DRIVE_W_EPS": cfg.drive_w_eps_rad_s,
        "DRIVE_W_STRIBECK": cfg.drive_w_stribeck_rad_s,
        "SLIDER_STIFFNESS": sl.stiffness_n_per_m, "SLIDER_PRELOAD": sl.preload_n,
        "SLIDER_COULOMB": sl.coulomb_n, "SLIDER_STRIBECK": sl.stribeck_n,
        "SLIDER_V_EPS": cfg.slider_v_eps_m_s, "SLIDER_V_STRIBECK": cfg.slider_v_stribeck_m_s,
        "STOP_K_LIN": cfg.stop_stiffness_n_per_m, "STOP_K_ROT": cfg.stop_stiffness_nm_per_rad,
        "STOP_WIDTH": cfg.stop_width_m, "LOCK_STIFFNESS": cfg.lock_stiffness, "LOCK_DAMPING": cfg.lock_damping,
        "LOCK": cond.lock, "GIRDLE_L0": sh.l0_m, "GIRDLE_STIFFNESS": sh.girdle_stiffness_n_per_m,
        "STRAPPED": np.asarray(cond.strapped, dtype=float), "HYST_WEIGHTS": tis.hysteresis_n_per_m,
        "HYST_THRESHOLDS": HYSTERESIS_THRESHOLDS_M, "TISSUE_ELASTIC": tis.elastic_n_per_m,
        "TISSUE_VISCOUS": tis.viscous_n_s_per_m, "TISSUE_RADIAL_K": tis.radial_stiffness_n_per_m,
        "TISSUE_RADIAL_D": tis.radial_damping_n_s_per_m, "TISSUE_TORSION": tis.torsion_nm_per_rad,
        "TISSUE_TILT": tis.tilt_nm_per_rad, "TISSUE_ROT_D": tis.rotational_damping_nm_s_per_rad,
        "SLIP_SMOOTHING": cfg.slip_smoothing, "SLIP_EPS": cfg.slip_direction_eps_m,
    }
    lay = param_layout()
    if set(values) != set(lay):
        raise RuntimeError(f"parameter layout mismatch: {sorted(set(values) ^ set(lay))}")
    out = np.zeros(_size(lay))
    for k, sl_ in lay.items():
        v = a(values[k])
        if v.size != sl_.stop - sl_.start:
            raise ValueError(f"{k}: {v.size} values for {sl_.stop - sl_.start} slots")
        out[sl_] = v
    return out



def write_native_params(m: mujoco.MjModel, p: Params, cond: Condition, cfg: SimConfig,
                        sex: str = "male") -> mujoco.MjModel:
    """Write a parameter set, a condition and a config into a native model, in place; returns ``m``.

    The same model fields as ``model.apply_numpy`` (geometry, masses, inertias, armature,
    damping) plus the plugin's ``coexos_params``; no recompilation.  Not while ``m`` is being
    stepped by another thread.
    """
    model_lib.write_numpy(m, p, sex)
    _numeric(m, PARAMS_FIELD)[:] = param_vector(p, cond, cfg)
    return m


# ---------------------------------------------------------------------------
# States, controls, rollouts

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def state_slices(m: mujoco.MjModel) -> dict[str, slice]:
    """Where qpos, qvel and the plugin (tissue) state sit in a ``mjSTATE_FULLPHYSICS`` vector."""
    out, adr = {}, 0
    for name, bit in mujoco.mjtState.__members__.items():
        value = int(bit)
        if name != "mjNSTATE" and value & int(STATE_SPEC) and value.bit_count() == 1:
            n = mujoco.mj_stateSize(m, value)
            out[name.removeprefix("mjSTATE_").lower()] = slice(adr, adr + n)
            adr += n
    return out


def initial_state(m: mujoco.MjModel, qpos, qvel=None, tissue=None) -> np.ndarray:
    """A full-physics state at ``qpos`` (velocities and tissue state zero unless given)."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    if qvel is not None:
        d.qvel[:] = qvel
    if tissue is not None:
        d.plugin_state[:] = tissue
    out = np.empty(mujoco.mj_stateSize(m, STATE_SPEC))
    mujoco.mj_getState(m, d, out, STATE_SPEC)
    return out


def controls(q_ref, qd_ref) -> np.ndarray:
    """(T, 10) control array: the references of R1-R5, then their rates."""
    return np.concatenate([np.asarray(q_ref, float), np.asarray(qd_ref, float)], axis=-1)


def rollout_batch(models, initial_states, ctrls, nthread: int | None = None, data=None):
    """``mujoco.rollout`` of (model, initial state, controls) lanes; returns ``(state, sensordata)``.

    ``models``: one model or one per lane; ``initial_states`` (B, nstate), ``ctrls`` (B, T, 10).
    ``state[:, t]`` is the state after step t; ``sensordata[:, t]`` is measured during step t.
    """
    from mujoco import rollout as mj_rollout
    m0 = models[0] if isinstance(models, (list, tuple)) else models
    nthread = nthread or min(os.cpu_count() or 1, len(np.atleast_2d(initial_states)))
    if data is None:
        data = [mujoco.MjData(m0) for _ in range(nthread)]
    return mj_rollout.rollout(models, data, np.atleast_2d(initial_states), ctrls)


def trajectory_from(m, state0, states, sensordata, q_ref, substeps: int):
    """Sample a native rollout like ``Simulator.rollout``: rows at the start of each log interval."""
    from coexos_id.physics.sim import Trajectory
    sl = state_slices(m)
    n_log = states.shape[0] // substeps
    before = np.concatenate([state0[None], states[:-1]])            # state at the start of each step
    idx = np.arange(n_log) * substeps
    dt = float(m.opt.timestep)
    s = before[idx]
    sens = sensordata[idx]
    torque, tissue = sensor_slices(m)
    return Trajectory(np.arange(n_log) * (dt * substeps), s[:, sl["qpos"]], s[:, sl["qvel"]],
                      np.asarray(q_ref, float)[idx], sens[:, torque], sens[:, tissue].reshape(n_log, 2, 3))
