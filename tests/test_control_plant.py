"""The simulated device's plant (the native engine, ``control.sim.plant.Plant``) against MJX.

The plant steps the C plugin with its own inputs on top: the drives' commanded torque in
``qfrc_applied``, the brakes as the plugin's position gains, the participant's muscle couples in
``xfrc_applied`` and their damping in ``dof_damping``.  Here the same inputs, recorded step by
step, drive ``physics.sim.Simulator``'s MJX step (``generalized_forces``, MJX's smooth dynamics,
Euler), an independent implementation of the same physics: trajectory, torque sensors (incl. the
commanded torque) and tissue forces must agree to float64 round-off.
"""

import dataclasses
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from coexos_id.model import pose
from coexos_id.control.sim.plant import Plant
from coexos_id.experiments import protocol
from coexos_id.model import build as model_lib
from coexos_id.model.params import HYSTERESIS_THRESHOLDS_M
from coexos_id.physics import forces as physics

REL = 1e-8
SPEC = protocol.experiment("IV", released=True, speed_deg_s=60.0, settle_s=0.1, hold_s=0.1)
N_SYNC, N_SUB = 150, 2                 # 300 plant steps of 1 ms


def rel_dev(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _drive(plant, k):
    """The drives' schedule of SYNC ``k``: braked, then released (R3 stays braked) with a PD towards
    a moving target plus a constant torque, then braked again where they are."""
    braked = np.ones(5, bool)
    if 20 <= k < 120:
        braked[[0, 1, 3, 4]] = False
    target = plant.brake_pos + np.array([0.0, 0.3, 0.0, 0.2, 0.0]) * min(k / 60, 1.0)
    tau = (np.array([300.0, 600.0, 100.0, 60.0, 20.0]) * (target - plant.q)
           - np.array([30.0, 60.0, 10.0, 5.0, 2.0]) * plant.w + np.array([0.0, 8.0, 0.0, 2.0, 0.0]))
    return braked, tau


@pytest.fixture(scope="module")
def recorded(default_params):
    """The plant's run, with every step's inputs and outputs."""
    plant = Plant(default_params, SPEC.condition(), SPEC, participant="active", torque_noise_nm=0.0, metrics=False)
    z0 = (plant.d.qpos.copy(), plant.d.qvel.copy())
    rows = {k: [] for k in ("xfrc", "extra", "kp", "kd", "q_ref", "qpos", "qvel", "sensor", "tissue")}
    step = plant.step

    def recording_step():
        step()
        d = plant.d
        kp, kd = plant.position_gains
        assert not d.ctrl[5:].any()                         # qd_ref = 0: the brakes hold still
        for key, value in (("xfrc", d.xfrc_applied), ("extra", plant.extra), ("kp", kp), ("kd", kd),
                           ("q_ref", d.ctrl[:5]), ("qpos", d.qpos), ("qvel", d.qvel)):
            rows[key].append(np.array(value))
    plant.step = recording_step
    for k in range(N_SYNC):
        if k == 30:
            plant.participant.start(plant.steps)
        braked, tau = _drive(plant, k)
        plant.set_brakes(braked)
        plant.advance(tau, N_SUB)
        rows["sensor"].append(plant.sensor.copy())
        rows["tissue"].append(plant.tissue_force.copy())
    return plant, z0, {k: np.stack(v) for k, v in rows.items()}


def _mjx_replay(sim, p, cond, damping, z0, rec):
    """``Simulator.step`` with the plant's extra inputs: commanded torque, couples, brake gains."""
    cfg = physics.default_sim_config()
    mx = model_lib.apply(sim.mx, sim.mj, p, sim.sex)
    mx = mx.replace(dof_damping=mx.dof_damping + damping)
    a = jnp.array(sim.idx.active_dof)

    def one(carry, inp):
        d, state = carry
        xfrc, extra, kp, kd, q_ref = inp
        w0 = d.qvel[a]
        step_cfg = dataclasses.replace(cfg, kp_nm_per_rad=kp, kd_nm_s_per_rad=kd)
        d = mjx.fwd_position(mx, d)
        f, state = physics.generalized_forces(sim.snapshot(mx, d), state, p, cond, q_ref, jnp.zeros(5), step_cfg,
                                              sim.layout)
        mt = mx.replace(dof_damping=mx.dof_damping + f.extra_damping)
        d = mjx.fwd_velocity(mt, d)
        d = d.replace(qfrc_applied=f.qfrc_applied.at[a].add(extra), xfrc_applied=xfrc)
        d = mjx.fwd_acceleration(mt, mjx.fwd_actuation(mt, d))
        d = mjx.euler(mt, d.replace(qacc=d.qacc_smooth))
        sensor = physics.sensor_torque_nm(f.drive_torque_nm + extra, w0, (d.qvel[a] - w0) / sim.dt, p.device.drives)
        return (d, state), (d.qpos, d.qvel, sensor, f.tissue_force_n)

    d0 = mjx.make_data(mx).replace(qpos=jnp.asarray(z0[0]), qvel=jnp.asarray(z0[1]))
    inputs = tuple(jnp.asarray(rec[k]) for k in ("xfrc", "extra", "kp", "kd", "q_ref"))
    _, out = jax.jit(lambda d, s, u: jax.lax.scan(one, (d, s), u))(d0, physics.initial_tissue_state(), inputs)
    return [np.asarray(x) for x in out]


def test_native_plant_matches_the_mjx_step_with_drives_brakes_and_participant(recorded, sim, default_params):
    plant, z0, rec = recorded
    assert plant.m.nbody == sim.mj.nbody and plant.m.nv == sim.mj.nv
    damping = np.zeros(sim.mj.nv)
    for dof, c in plant.participant.joint_damping().items():
        damping[dof] += c
    qpos, qvel, sensor, tissue = _mjx_replay(sim, default_params, SPEC.condition(), damping, z0, rec)
    last = np.arange(N_SYNC) * N_SUB + N_SUB - 1           # the step whose readings a SYNC's advance leaves
    devs = {"qpos": rel_dev(rec["qpos"], qpos), "qvel": rel_dev(rec["qvel"], qvel),
            "sensor": rel_dev(rec["sensor"], sensor[last]), "tissue": rel_dev(rec["tissue"], tissue[last])}
    assert max(devs.values()) < REL, devs
    # not vacuous: the drives moved under their torque, the brakes held, the participant pushed, the cuffs loaded
    released = rec["kp"][:, 1] == 0.0
    assert released.any() and (~released).any() and (rec["kp"][:, 2] > 0).all()
    assert np.ptp(rec["qpos"][:, plant.a_q[1]]) > 0.1 and np.ptp(rec["qpos"][:, plant.a_q[2]]) < 1e-3
    assert np.abs(rec["xfrc"]).max() > 1.0 and np.abs(rec["extra"]).max() > 5.0
    assert np.abs(rec["tissue"]).max() > 1.0
    # the sensors read the commanded torque as well: without it they would be off by it
    assert rel_dev(rec["sensor"] - rec["extra"][last], sensor[last]) > 100 * REL


def test_interaction_torque_is_the_tissue_force_on_the_drives(recorded, default_params):
    """The plant's metric (NumPy force laws on the plugin's tissue state) against the JAX tissue law
    on the same state: the generalized force of both cuffs on R1-R5."""
    plant, _, _ = recorded
    got = plant.interaction_torque()
    cfg = physics.default_sim_config()
    m, d = plant.m, plant.d
    n = len(HYSTERESIS_THRESHOLDS_M)
    state = d.plugin_state[int(m.plugin_stateadr[0]):]
    want = np.zeros(m.nv)
    for c, (exo, arm) in enumerate(plant.cuff_sites):
        jac = np.zeros((4, 3, m.nv))
        mujoco.mj_jacSite(m, d, jac[0], jac[1], exo)
        mujoco.mj_jacSite(m, d, jac[2], jac[3], arm)
        f, t, *_ = physics.tissue_wrench(
            jnp.asarray(d.site_xpos[exo]), jnp.asarray(d.site_xmat[exo].reshape(3, 3)), jnp.asarray(d.site_xpos[arm]),
            jnp.asarray(d.site_xmat[arm].reshape(3, 3)), jnp.asarray((jac[2] - jac[0]) @ d.qvel),
            jnp.asarray((jac[3] - jac[1]) @ d.qvel), jnp.asarray(state[n * c:n * (c + 1)]),
            jnp.asarray(state[2 * n + c]), default_params.participant.tissue, c, cfg)
        want -= jac[0].T @ np.asarray(f) + jac[1].T @ np.asarray(t)
    np.testing.assert_allclose(got, want[plant.a_d], rtol=1e-10, atol=1e-10)
    assert np.abs(got).max() > 0.1


@pytest.mark.parametrize("side", ("right", "left"))
def test_strapping_pose_equals_the_simulators(side):
    """The plant's NumPy strapping pose = the MJX simulator's traced one = MuJoCo's own quaternion
    algebra (``mju_axisAngle2Quat``, ``mju_mulQuat``) for the shoulder."""
    import mujoco

    from coexos_id.physics.sim import Simulator
    rng = np.random.default_rng(3)
    sim = Simulator(side, "male", substeps=1)
    src = pose.strapping_source(sim.mj)
    for _ in range(5):
        q = rng.uniform(-1.5, 1.5, 5)
        qpos = pose.strapping_qpos(src, q, side)
        np.testing.assert_allclose(qpos, np.asarray(sim.initial_qpos(jnp.asarray(q))), atol=1e-15)
        parts = []
        for axis, angle in (([0, 0, 1], q[0]), ([0, -1, 0], q[1]), ([0, 0, -1], q[2])):
            quat = np.zeros(4)
            mujoco.mju_axisAngle2Quat(quat, np.array(axis, float), angle)
            parts.append(quat)
        ab, abc = np.zeros(4), np.zeros(4)
        mujoco.mju_mulQuat(ab, parts[0], parts[1])
        mujoco.mju_mulQuat(abc, ab, parts[2])
        if side == "left":
            abc *= [1.0, 1.0, -1.0, -1.0]
        sh = sim.idx.shoulder_qpos
        np.testing.assert_allclose(qpos[sh:sh + 4], abc, atol=1e-15)
        np.testing.assert_array_equal(qpos[list(sim.idx.active_qpos)], q)


def test_plant_step_calls_no_jax(default_params):
    """The plant's step path (SYNC after SYNC, brakes switching, participant active, metrics on) runs
    MuJoCo and NumPy only."""
    plant = Plant(default_params, SPEC.condition(), SPEC, participant="adapting", metrics=True)
    plant.participant.start(0)
    seen = set()

    def prof(frame, event, arg):
        if event == "call":
            seen.add(frame.f_globals.get("__name__", ""))
        elif event == "c_call":
            seen.add(getattr(arg, "__module__", None) or "")
    sys.setprofile(prof)
    try:
        for k in range(40):
            braked, tau = _drive(plant, k + 10)
            plant.set_brakes(braked)
            plant.advance(tau, N_SUB)
            plant.sensor_reading()
            plant.humeral_elevation()
    finally:
        sys.setprofile(None)
    assert any(s.startswith("coexos_id.control.sim") for s in seen)
    assert sorted(s for s in seen if s.split(".")[0] in ("jax", "jaxlib")) == []
    assert np.isfinite(plant.q).all() and plant.steps == 40 * N_SUB
