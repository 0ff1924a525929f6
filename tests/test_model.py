"""MJCF files, model building, the MJX feature check, mirroring, parameter writing and Pinocchio."""

import tempfile

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from coexos_id.experiments import protocol
from coexos_id.model import build as model
from coexos_id.model import names
from coexos_id.model.anthropometry import reference_segments, segments_table
from coexos_id.physics.native import engine

SCENES = ["coexos.xml", "arm.xml", "scene.xml"]


def _warnings(d):
    return {mujoco.mjtWarning(i).name: w.number for i, w in enumerate(d.warning) if w.number}


@pytest.mark.parametrize("xml", SCENES)
def test_every_model_file_steps_2s_without_warning(xml):
    m = mujoco.MjModel.from_xml_path(str(model.MODELS_DIR / xml))
    model.check_mjx_supported(m)
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d, nstep=int(2.0 / m.opt.timestep))
    assert not _warnings(d), _warnings(d)
    assert np.isfinite(d.qpos).all()


@pytest.mark.parametrize("side", names.SIDES)
def test_scene_with_physics_steps_2s_without_warning(side, sim_config, default_params):
    from coexos_id.physics.sim import Simulator
    sim = Simulator(side, substeps=5)
    spec = protocol.experiment("IV", speed_deg_s=60.0, settle_s=0.1)
    q, qd, _ = protocol.reference(spec, sim.dt)
    m = engine.native_model(side, sim.dt)
    engine.write_native_params(m, default_params, spec.condition(), sim_config)
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, engine.initial_state(m, sim.initial_qpos(q[0], np)), engine.STATE_SPEC)
    for i in range(2000):
        d.ctrl[:] = engine.controls(q[i], qd[i])
        mujoco.mj_step(m, d)
    warnings = {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(d.warning) if w.number}
    assert not warnings, warnings
    # the drives followed the reference: R2 within 1 deg
    assert abs(d.qpos[sim.idx.active_qpos[1]] - q[1999, 1]) < np.radians(1.0)


def test_model_has_the_papers_joints():
    m = model.base_model()
    joints = [m.joint(i).name for i in range(m.njnt)]
    assert tuple(j for j in joints if j in names.EXO_JOINTS) == names.EXO_JOINTS
    rng = {j: m.jnt_range[m.joint(j).id] for j in names.SLIDERS}
    np.testing.assert_allclose(rng["P1"], [-0.05, 0.05])     # Table 4: D1
    np.testing.assert_allclose(rng["P2"], [-0.05, 0.05])     # D2
    np.testing.assert_allclose(rng["P3"], [0.0, 0.12])       # D3
    # R2 sits d0 = 30 mm above the GH: the exo base body
    assert m.body(names.P1_CARRIAGE).pos[2] == pytest.approx(0.03)
    # gear ratios (Table 3) times estimated rotor inertia give the armature
    arm = [m.dof_armature[m.jnt_dofadr[m.joint(j).id]] for j in names.ACTIVE_JOINTS]
    np.testing.assert_allclose(arm, np.array([1e-4, 1e-4, 0.4e-4, 0.4e-4, 0.4e-4]) * np.array([80, 120, 120, 50, 120]) ** 2)


def test_xml_defaults_equal_the_reference_participant(default_params):
    m = model.base_model()
    m2 = model.apply_numpy(m, default_params)
    for field in ("body_pos", "body_ipos", "body_mass", "body_inertia", "site_pos", "dof_armature", "dof_damping"):
        np.testing.assert_allclose(getattr(m2, field), getattr(m, field), atol=2e-6, err_msg=field)
    seg = segments_table(reference_segments())
    assert m.body(names.HUMERUS).mass == pytest.approx(seg[0, 1], rel=1e-5)


def test_apply_changes_mjx_model_like_numpy(default_params):
    import jax

    from coexos_id.model import params
    flat = params.to_flat(default_params)
    flat["arm.upper_arm_length_m"] = 0.31
    flat["geometry.d0_m"] = 0.04
    flat["drives.R3.armature_kg_m2"] = 0.9
    p = params.from_flat(flat)
    m = model.base_model()
    mx = jax.jit(lambda p: model.apply(model.put_model(m), m, p))(p)
    mn = model.apply_numpy(m, p)
    for field in ("body_pos", "body_mass", "body_inertia", "dof_armature", "dof_damping", "site_pos"):
        np.testing.assert_allclose(np.asarray(getattr(mx, field)), getattr(mn, field), atol=1e-12, err_msg=field)
    assert mn.body(names.R4_LINK).pos[2] == pytest.approx(-(0.04 + 0.31))


@pytest.mark.parametrize("edit, message", [
    (lambda s: setattr(s.joint("P3"), "limited", 1), "joint limits on P3"),
    (lambda s: setattr(s.joint("R2"), "frictionloss", 0.5), "frictionloss on R2"),
    (lambda s: setattr(s.joint("P1"), "stiffness", np.array([100.0, 0, 0])), "joint stiffness"),
    (lambda s: s.add_equality(type=mujoco.mjtEq.mjEQ_CONNECT, name1="ua_cuff", name2="humerus",
                              objtype=mujoco.mjtObj.mjOBJ_BODY), "equality constraint"),
])
def test_features_mjx_would_ignore_are_refused(edit, message):
    spec = model.load_spec()
    edit(spec)
    with pytest.raises(model.ModelError, match=message):
        model.compile_model(spec)


def test_left_arm_is_the_mirror_image():
    right, left = model.base_model("right"), model.base_model("left")
    dr, dl = mujoco.MjData(right), mujoco.MjData(left)
    rng = np.random.default_rng(3)
    q = rng.uniform(-0.8, 0.8, right.nq)
    q[14:18] = q[14:18] / np.linalg.norm(q[14:18])      # shoulder quaternion
    dr.qpos[:] = q
    dl.qpos[:] = q * np.where(np.arange(right.nq) == 16, -1, 1) * np.where(np.arange(right.nq) == 17, -1, 1)
    mujoco.mj_kinematics(right, dr)
    mujoco.mj_kinematics(left, dl)
    np.testing.assert_allclose(dl.site_xpos, dr.site_xpos * [-1, 1, 1], atol=1e-12)


def test_exported_mjcf_reloads_with_the_parameters(tmp_path, default_params):
    from coexos_id.model import params
    flat = params.to_flat(default_params)
    flat["arm.forearm_mass_kg"] = 1.5
    p = params.from_flat(flat)
    m = mujoco.MjModel.from_xml_string(model.export_mjcf(p, tmp_path / "fitted.xml"))
    assert m.body(names.FOREARM).mass == pytest.approx(1.5)
    # MJCF text keeps 6 significant digits
    np.testing.assert_allclose(m.body_inertia, model.apply_numpy(model.base_model(), p).body_inertia, rtol=1e-5)


def _pin_model(xml):
    with tempfile.NamedTemporaryFile("w", suffix=".xml", delete=False) as f:
        f.write(xml)
    return pin.buildModelFromMJCF(f.name)


@pytest.mark.parametrize("side", names.SIDES)
def test_pinocchio_gravity_matches_mujoco(side, default_params):
    """Gravity torques of R1-R5 from Pinocchio (same MJCF) and MuJoCo agree to 1e-6 N*m at random poses."""
    xml = model.export_mjcf(default_params, side=side, source=model.MODELS_DIR / "coexos.xml")
    pm = _pin_model(xml)
    pd = pm.createData()
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(11)
    for _ in range(20):
        d.qpos[:] = rng.uniform(-1.2, 1.2, m.nq)
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        q = pin.neutral(pm)
        for j in names.EXO_JOINTS:
            q[pm.joints[pm.getJointId(j)].idx_q] = d.qpos[m.jnt_qposadr[m.joint(j).id]]
        g = pin.computeGeneralizedGravity(pm, pd, q)
        for j in names.ACTIVE_JOINTS:
            assert g[pm.joints[pm.getJointId(j)].idx_v] == pytest.approx(
                d.qfrc_bias[m.jnt_dofadr[m.joint(j).id]], abs=1e-6), j
