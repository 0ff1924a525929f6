"""The controller's model: the force laws in NumPy equal to JAX, the GH table, Pinocchio terms against MuJoCo,
J^T against virtual work, and the rest prediction against the simulated device's plant held by its brakes."""

import copy
import math

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from coexos_id.control.compensation import Compensator
from coexos_id.control.identified import numpy_tree
from coexos_id.experiments import protocol
from coexos_id.model import build as model
from coexos_id.model import kinematics, names
from coexos_id.model.params import HYSTERESIS_THRESHOLDS_M
from coexos_id.physics import forcelaws
from coexos_id.physics import forces as physics


def test_play_update_in_numpy_equals_jax():
    rng = np.random.default_rng(1)
    thr = np.asarray(HYSTERESIS_THRESHOLDS_M)
    for _ in range(50):
        slip = rng.uniform(-1.2, 1.2, 6) * thr
        du = float(rng.choice([0.0, 1e-9, -3e-8]) + rng.normal(0, 2e-3))
        want = physics.play_update(jnp.asarray(slip), jnp.asarray(du), jnp.asarray(thr), 0.1, 1e-7)
        np.testing.assert_allclose(forcelaws.play_update(slip, du, thr, 0.1, 1e-7), np.asarray(want), atol=1e-15)


def test_tissue_wrench_and_friction_in_numpy_equal_jax(default_params, sim_config):
    rng = np.random.default_rng(2)
    t = default_params.participant.tissue
    tn = numpy_tree(t)
    for cuff in (0, 1):
        R1 = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        R2 = R1 @ _small_rot(rng.normal(0, 0.1, 3))
        args = (rng.normal(0, 0.1, 3), R1, rng.normal(0, 0.1, 3), R2, rng.normal(0, 0.05, 3), rng.normal(0, 0.5, 3),
                rng.uniform(-1, 1, 6) * 1e-3, float(rng.normal(0, 1e-2)))
        got = forcelaws.tissue_wrench(*args, tn, cuff, float(sim_config.slip_smoothing),
                                     float(sim_config.slip_direction_eps_m))
        want = physics.tissue_wrench(*[jnp.asarray(a) for a in args], t, cuff, sim_config)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g, np.asarray(w), atol=1e-12)
    v = rng.normal(0, 0.05, 5)
    dr = default_params.device.drives
    f, _ = physics.smooth_friction(jnp.asarray(v), dr.coulomb_nm, dr.stribeck_nm, 0.05, 0.01)
    np.testing.assert_allclose(forcelaws.smooth_friction_force(v, np.asarray(dr.coulomb_nm), np.asarray(dr.stribeck_nm), 0.05, 0.01),
                               np.asarray(f), atol=1e-13)


def test_girdle_spring_and_balance_in_numpy_equal_jax(default_params):
    """The laws the controller shares with the MJX step (girdle towards Eq. 5 at the humeral elevation,
    spring with preload, R2 balance spring): one function each, the same numbers in both namespaces."""
    rng = np.random.default_rng(5)
    sh, dr, sl = default_params.participant.shoulder, default_params.device.drives, default_params.device.sliders
    l0, k = float(sh.l0_m), float(sh.girdle_stiffness_n_per_m)
    for _ in range(20):
        R = _small_rot(rng.normal(0, 1.2, 3))
        q_gh = rng.normal(0, 0.02, 3)
        phi = forcelaws.humeral_elevation_rad(R)
        assert phi == pytest.approx(float(physics.humeral_elevation_rad(jnp.asarray(R))), abs=1e-15)
        np.testing.assert_allclose(forcelaws.girdle_target_m(R, l0),
                                   np.asarray(kinematics.gh_displacement_m(jnp.asarray(phi), l0)), atol=1e-15)
        np.testing.assert_allclose(forcelaws.girdle_force(q_gh, forcelaws.girdle_target_m(R, l0), k),
                                   np.asarray(physics.girdle_force(jnp.asarray(q_gh), jnp.asarray(R), sh.l0_m,
                                                                   sh.girdle_stiffness_n_per_m)), atol=1e-9)
        q = rng.normal(0, 0.05, 4)
        np.testing.assert_allclose(forcelaws.spring_force(q, np.asarray(sl.stiffness_n_per_m), np.asarray(sl.preload_n)),
                                   np.asarray(physics.spring_force(jnp.asarray(q), sl.stiffness_n_per_m, sl.preload_n)),
                                   atol=1e-12)
        q2 = float(rng.uniform(0, 2.5))
        assert forcelaws.balance_spring_torque(q2, float(dr.balance_r2_nm)) == pytest.approx(
            float(forcelaws.balance_spring_torque(jnp.asarray(q2), dr.balance_r2_nm, jnp)), abs=1e-13)


def _small_rot(r):
    out = np.zeros(9)
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, r / (np.linalg.norm(r) + 1e-300), np.linalg.norm(r))
    mujoco.mju_quat2Mat(out, q)
    return out.reshape(3, 3)


@pytest.fixture(scope="module")
def comps(default_params):
    out = {}
    for name, spec in (("IV_locked", protocol.experiment("IV")), ("IV_released", protocol.experiment("IV", released=True)),
                       ("III", protocol.experiment("III"))):
        c = spec.condition()
        out[name] = (spec, Compensator(default_params, locked=np.asarray(c.lock), strapped=np.asarray(c.strapped)))
    return out


def test_gh_table_equals_the_kinematics(comps, default_params):
    _, c = comps["IV_locked"]
    phi = np.radians(np.linspace(-20.0, 170.0, 97)) + 1e-4
    want = np.asarray(kinematics.gh_displacement_m(phi, float(default_params.participant.shoulder.l0_m)))
    got = np.array([c.gh_displacement(x) for x in phi])
    np.testing.assert_allclose(got, want, atol=2e-7)        # 0.05 deg table, piecewise-linear Eq. 5


def test_gravity_term_equals_mujoco_bias(comps, default_params):
    """Pinocchio gravity of the exo (active rows) minus the balance spring = MuJoCo's qfrc_bias of the
    same exported MJCF, minus the spring."""
    _, c = comps["IV_released"]
    xml = model.export_mjcf(default_params, source=model.MODELS_DIR / "coexos.xml")
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    act = [m.jnt_dofadr[m.joint(j).id] for j in names.ACTIVE_JOINTS]
    for _ in range(10):
        q = c._exo_q(rng.uniform(-1, 1, 5), rng.uniform(-0.02, 0.02, 6))
        for j in names.EXO_JOINTS:
            d.qpos[m.jnt_qposadr[m.joint(j).id]] = q[c.exo.joints[c.jid[j]].idx_q]
        mujoco.mj_forward(m, d)
        want = d.qfrc_bias[act].copy()
        want[1] -= float(default_params.device.drives.balance_r2_nm) * math.sin(d.qpos[m.jnt_qposadr[m.joint("R2").id]])
        np.testing.assert_allclose(c.gravity(q), want, atol=1e-9)


def test_jacobian_transpose_equals_virtual_work(comps):
    """tau = J^T W: the torque of a cuff wrench equals its work per unit joint motion (central FD)."""
    _, c = comps["III"]
    rng = np.random.default_rng(4)
    q_act = np.array([1.5, 0.9, 0.1, 0.8, 0.2])
    est, ev = c.equilibrium(q_act, 30, advance=False)
    W = np.zeros((2, 6))
    W[:, :3] = rng.normal(0, 10, (2, 3))                      # forces only: work = F . dx
    tau = c.torque_of(W, ev.J_exo)
    ex, ed = c.exo, c.exo.createData()
    import pinocchio as pin
    h = 1e-6
    for i in range(5):
        pos = []
        for s in (+1, -1):
            q = est.q_exo.copy()
            q[c.active_q[i]] += s * h
            pin.framesForwardKinematics(ex, ed, q)
            pos.append(np.stack([ed.oMf[f].translation.copy() for f in c.cuff_frames]))
        work = sum(W[k, :3] @ (pos[0][k] - pos[1][k]) for k in range(2)) / (2 * h)
        assert tau[i] == pytest.approx(work, rel=1e-6, abs=1e-7)


def test_left_side_terms_mirror_the_right(default_params):
    spec = protocol.experiment("III")
    c = spec.condition()
    right = Compensator(default_params, side="right", locked=np.asarray(c.lock), strapped=np.asarray(c.strapped))
    left = Compensator(default_params, side="left", locked=np.asarray(c.lock), strapped=np.asarray(c.strapped))
    q = np.array([1.4, 1.1, 0.1, 0.9, 0.1])
    tr, tl = right.terms(q, np.zeros(5), n_iter=40), left.terms(q, np.zeros(5), n_iter=40)
    for name in ("gravity_nm", "support_nm", "misalignment_nm"):
        np.testing.assert_allclose(getattr(tl, name), getattr(tr, name), atol=1e-6, err_msg=name)


@pytest.mark.parametrize("case, phi_deg, tol_nm", [("IV_locked", 100.0, 0.5), ("IV_released", 60.0, 0.5),
                                                   ("III", 60.0, 0.5)])
def test_rest_prediction_matches_the_plant_held_by_its_brakes(default_params, comps, case, phi_deg, tol_nm):
    """Exoskeleton held still (every drive braked: the stiff position gains), relaxed arm settled: the
    torque sensors read what the controller's model predicts (gravity + arm support + misalignment),
    joint by joint."""
    from coexos_id.control.sim.plant import Plant
    spec, c = comps[case]
    q0 = np.array([math.radians(spec.plane_deg), math.radians(phi_deg), 0.0, math.radians(180 - spec.elbow_deg), 0.0])
    plant = Plant(default_params, spec.condition(), spec, torque_noise_nm=0.0, metrics=False)
    plant.reset(q0)
    plant.advance(np.zeros(5), 2500)
    sensor = plant.sensor_reading()
    c.reset()
    pred = c.rest_torque(plant.q, n_iter=60)
    assert abs(sensor[1]) > 10.0                            # a real load on R2
    np.testing.assert_allclose(pred, sensor, atol=tol_nm)
    # without the arm's support the prediction is off by the arm's weight: the test can fail
    t = c.terms(plant.q, np.zeros(5), n_iter=5, advance=False)
    assert abs(t.gravity_nm[1] + t.misalignment_nm[1] - sensor[1]) > 5.0


# ---------------------------------------------------------------------------- the modes' control laws

@pytest.fixture(scope="module")
def laws(comps):
    from coexos_id.control.modes import ControlLaw
    from coexos_id.control.profile import load_profile
    prof = load_profile(real_bus=False)
    spec, c = comps["IV_locked"]
    q_ref, qd_ref, _ = protocol.reference(spec, prof.bus.period_s)
    make = lambda mode, **kw: ControlLaw(prof, mode, c, q_ref if mode in ("passive", "assist") else None,
                                          qd_ref if mode in ("passive", "assist") else None, **kw)
    return prof, q_ref, make


def _ff(prof, mode, t):
    m = prof.modes[mode]
    return (t.gravity_nm + m.arm_support * t.support_nm + m.friction_gain * t.friction_nm
            + m.misalignment_gain * t.misalignment_nm)


def test_mode_laws_combine_the_terms_as_documented(laws):
    prof, q_ref, make = laws
    kp, kd = prof.array("kp_nm_per_rad"), prof.array("kd_nm_s_per_rad")
    k = 2500                                              # mid-elevation
    q = q_ref[k] + np.array([0.0, -0.02, 0.0, 0.01, 0.0])
    w = np.array([0.0, 0.2, 0.0, 0.0, 0.0])
    for mode in ("passive", "transparent", "assist", "resistance"):
        law = make(mode)
        law.start(q_ref[0], 1)
        tau = law(k, q, w, 1.0)
        t = law.last_terms
        ff = _ff(prof, mode, t)
        if mode == "passive":
            qr, qdr = law.reference(k)
            want = kp * (qr - q) + kd * (qdr - w) + ff
        elif mode == "transparent":
            want = ff
        elif mode == "assist":                            # 0.02 rad behind: inside the 0.1 rad tunnel
            want = ff
        else:
            want = ff - np.asarray(prof.modes["resistance"].viscous_nm_s_per_rad) * w
        np.testing.assert_allclose(tau, want, atol=1e-9, err_msg=mode)
    # assist: beyond the tunnel the PD (scaled) pulls towards the task, only by the excess
    law = make("assist")
    law.start(q_ref[0], 1)
    lag = np.array([0.0, -0.25, 0.0, 0.0, 0.0])
    tau = law(k, q_ref[k] + lag, np.zeros(5), 1.0)
    m = prof.modes["assist"]
    qr, qdr = law.reference(k)
    excess = 0.25 - m.tunnel_rad
    assert tau[1] - _ff(prof, "assist", law.last_terms)[1] == pytest.approx(m.assist_gain * (kp[1] * excess + kd[1] * qdr[1]))
    assert m.arm_support == 0.5 and law.last_terms.support_nm[1] > 1.0   # part of the arm's weight is carried


def test_soft_start_blends_hold_into_the_mode_and_no_feedforward_is_zero(laws):
    prof, q_ref, make = laws
    law = make("transparent")
    q0 = q_ref[2500]
    law.start(q0, 1)
    q = q0 + np.array([0.0, 0.05, 0.0, 0.0, 0.0])
    tau0 = law(0, q, np.zeros(5), 0.0)
    np.testing.assert_allclose(tau0, law.hold(q, np.zeros(5)))          # gain 0: the PD hold of the start pose
    assert tau0[1] == pytest.approx(-prof.joints[1].kp_nm_per_rad * 0.05)
    half = law(0, q, np.zeros(5), 0.5)
    full = law(0, q, np.zeros(5), 1.0)
    np.testing.assert_allclose(half, 0.5 * tau0 + 0.5 * full, atol=1e-9)
    bare = make("transparent", feedforward=False)
    bare.start(q0, 1)
    assert np.abs(bare(0, q, np.zeros(5), 1.0)).max() == 0.0             # the uncompensated baseline


def test_virtual_walls_push_back_near_the_position_limits(laws):
    prof, q_ref, make = laws
    law = make("transparent", feedforward=False)
    law.start(q_ref[0], 1)
    j = prof.joints[3]
    inside = j.position_min_rad + prof.safety.virtual_wall_rad - 0.02
    q = np.array([1.57, 0.5, 0.0, inside, 0.0])
    tau = law(0, q, np.array([0.0, 0.0, 0.0, -0.3, 0.0]), 1.0)
    assert tau[3] == pytest.approx(j.kp_nm_per_rad * 0.02 + j.kd_nm_s_per_rad * 0.3)
    assert np.abs(tau[[0, 1, 2, 4]]).max() == 0.0
    tau_out = law(0, q, np.array([0.0, 0.0, 0.0, +0.3, 0.0]), 1.0)        # leaving the wall: no damping against it
    assert tau_out[3] == pytest.approx(j.kp_nm_per_rad * 0.02)


def test_adapting_participant_holds_the_task_axis_and_yields_off_it():
    """The simulated volunteer's shoulder couple: ``active`` is equally stiff about every axis,
    ``adapting`` (paper §5: participants adjust their posture to reduce constraint forces) as stiff
    about the task's elevation axis and ``k_off_task`` about the others (gravity off: the couple is
    the PD alone)."""
    from coexos_id.control.sim.participant import Participant
    from coexos_id.model import pose
    spec = protocol.experiment("IV", speed_deg_s=60.0, settle_s=0.2, hold_s=0.3)
    m = copy.copy(model.base_model("right"))            # its gravity is switched off below
    parts = {kind: Participant(kind, m, spec) for kind in ("active", "adapting")}
    d = mujoco.MjData(m)
    q_ref, _, _ = protocol.reference(spec, float(m.opt.timestep))
    k = int(np.argmax(q_ref[:, 1]))                                   # top of the elevation
    R_des = parts["active"].R_des[k]
    n = parts["adapting"].task_axis
    axial = R_des[:, 2]                                               # the humerus's long axis
    assert abs(n @ axial) < 1e-9 and abs(np.linalg.norm(n) - 1.0) < 1e-12
    sq = int(m.jnt_qposadr[m.joint(names.SHOULDER).id])
    hum = m.body(names.HUMERUS).id
    gravity = m.opt.gravity.copy()
    m.opt.gravity[:] = 0.0
    try:
        for axis in (n, axial):
            delta = 0.05
            rot = np.empty(9)
            mujoco.mju_axisAngle2Quat(quat := np.empty(4), axis, -delta)
            mujoco.mju_quat2Mat(rot, quat)
            d.qpos[:] = pose.strapping_qpos(pose.strapping_source(m), q_ref[k])
            mujoco.mj_kinematics(m, d)
            R_parent = d.xmat[m.body_parentid[hum]].reshape(3, 3)
            R_q = R_parent.T @ rot.reshape(3, 3) @ R_des              # humerus rotated by -delta about axis
            mujoco.mju_mat2Quat(qh := np.empty(4), R_q.ravel())
            d.qpos[sq:sq + 4] = qh
            mujoco.mj_kinematics(m, d)
            for kind, part in parts.items():
                part.start_step = None
                part.start(0)
                d.xfrc_applied[:] = 0.0
                part.apply(m, d, k)
                couple = d.xfrc_applied[hum, 3:] + d.xfrc_applied[m.body(names.FOREARM).id, 3:]
                stiff = part.k_s if (kind == "active" or axis is n) else part.k_off
                np.testing.assert_allclose(couple, stiff * math.sin(delta) * axis, atol=1e-3 * stiff * delta)
    finally:
        m.opt.gravity[:] = gravity
    assert parts["adapting"].k_off < 0.2 * parts["adapting"].k_s
