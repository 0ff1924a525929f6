"""The problems of benchmarks/fit_vs_mujoco_sysid are the same for both tools (C MuJoCo and the native engine
only, no JAX compiles): Table 1's bare MJCF, Table 2's full model through the plugin."""

from __future__ import annotations

import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from coexos_id.model import names
from coexos_id.physics import forces as physics

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks" / "fit_vs_mujoco_sysid"))
import plugin as PL
import problem as PB


@pytest.fixture(scope="module")
def specs():
    return PB.parameter_specs()


@pytest.fixture(scope="module")
def truth_model():
    return PB.bare_spec().compile()


@pytest.fixture(scope="module")
def trials(truth_model):
    return PB.make_trials(truth_model, participants=2, horizon_s=1.5, speed_deg_s=45.0, noise_m=2e-4, seed=3)


def test_bare_model_structure(truth_model):
    m = truth_model
    joints = {m.joint(i).name for i in range(m.njnt)}
    assert joints == set(names.ACTIVE_JOINTS) | set(PB.FITTED_SLIDERS)
    assert m.nu == 5 and m.nsensordata == 2
    cfg = physics.default_sim_config()
    for i, j in enumerate(names.ACTIVE_JOINTS):
        a = m.actuator(f"drive_{j}")
        assert a.trnid[0] == m.joint(j).id
        assert a.gainprm[0] == pytest.approx(float(cfg.kp_nm_per_rad[i]))
        assert a.biasprm[2] == pytest.approx(-float(cfg.kd_nm_s_per_rad[i]))
    base = mujoco.MjModel.from_xml_path(str(PB.EXO_XML))
    for body, kg in PB.PAYLOAD_KG.items():
        assert m.body(body).mass[0] == pytest.approx(base.body(body).mass[0] + kg)


def test_values_reach_the_compiled_model(specs):
    vals = {p.name: p.lo + (0.3 + 0.1 * i) * (p.hi - p.lo) for i, p in enumerate(specs)}
    m = PB.bare_spec(vals).compile()
    for p in specs:
        j = m.joint(p.joint)
        got = {"stiffness": m.jnt_stiffness[j.id], "damping": m.dof_damping[j.dofadr[0]],
               "frictionloss": m.dof_frictionloss[j.dofadr[0]]}[p.attribute]
        assert got == pytest.approx(vals[p.name])
        assert p.lo < p.truth < p.hi and p.lo < p.initial < p.hi and p.initial != p.truth


def test_sensor_rows_are_slider_positions_at_step_start(truth_model, trials):
    """The MJX residual compares qpos before each step with sensor row k: check that layout in C."""
    m, t = truth_model, trials[1]
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, t.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    q_adr = [m.jnt_qposadr[m.joint(j).id] for j in PB.FITTED_SLIDERS]
    before = []
    for k in range(t.ctrl.shape[0] - 1):
        before.append(d.qpos[q_adr].copy())
        d.ctrl[:] = t.ctrl[k]
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(np.array(before), t.sensor_clean, atol=1e-12)
    # the sliders do move: the data carry information about the parameters
    assert np.ptp(t.sensor_clean[:, 0]) > 5e-3


def test_sysid_objective_is_the_weighted_one(truth_model, trials, specs):
    """mujoco.sysid's residual at any x = (measured - C prediction) * channel_weights: both tools fit one objective."""
    pytest.importorskip("absl")
    from mujoco.sysid._src import (
        model_modifier,
        parameter,
        residual,
        timeseries,
        trajectory,
    )

    x0 = np.array([p.initial for p in specs])
    pd = parameter.ParameterDict()
    for p in specs:
        pd.add(parameter.Parameter(p.name, p.truth, p.lo, p.hi,
                                   modifier=lambda s, prm, _p=p: PB.set_attribute(s, _p.joint, _p.attribute,
                                                                                  prm.value[0])))
    spec = PB.bare_spec()
    ms = trajectory.ModelSequences(
        "b", spec, [t.name for t in trials], [t.initial_state for t in trials],
        [timeseries.TimeSeries(t.time_s, t.ctrl) for t in trials],
        [timeseries.TimeSeries.from_names(t.sensor_time_s, t.sensor, truth_model) for t in trials])
    build = lambda prm: model_modifier.apply_param_modifiers(prm, spec)
    r_sysid = residual.model_residual(x0, pd, build, ms.measured_rollout, n_threads=1)[0]

    guess = PB.bare_spec({p.name: p.initial for p in specs}).compile()
    pred = PB.make_trials(guess, participants=2, horizon_s=1.5, speed_deg_s=45.0, noise_m=0.0, seed=3)
    ours = np.concatenate([((t.sensor - q.sensor_clean) * PB.channel_weights(t)).ravel()
                           for t, q in zip(trials, pred)])
    np.testing.assert_allclose(r_sysid, ours, rtol=1e-9, atol=1e-12)
    assert np.linalg.norm(ours) > 3 * np.linalg.norm(
        np.concatenate([((t.sensor - t.sensor_clean) * PB.channel_weights(t)).ravel() for t in trials]))


# ---------------------------------------------------------------------------
# Table 2: the full model through the plugin (plugin.py)


@pytest.fixture(scope="module")
def plugin_problem():
    """Table 2's set-up on 0.5 s of each trial (the fit problem on the native engine: nothing compiles)."""
    import plugin_fits as PF
    return PF.setup(0.5, 5, 1e-6)


def test_plugin_targets_are_numeric_slots_and_joint_damping(plugin_problem):
    from coexos_id.physics.native import engine
    _, _, _, pb, targets, x0, _ = plugin_problem
    lay = engine.param_layout()
    slot = lambda key, i=0: lay[key].start + i
    expect = {"sliders.P3.stiffness_n_per_m": ((slot("SLIDER_STIFFNESS", 2),), ()),
              "sliders.P3.coulomb_n": ((slot("SLIDER_COULOMB", 2),), ()),
              "sliders.P3.viscous_n_s_per_m": ((), (("dof_damping", names.P3),)),
              "tissue.upper_arm.elastic_n_per_m": ((slot("TISSUE_ELASTIC", 0),), ()),
              "shoulder.l0_m": ((slot("GIRDLE_L0"),), ())}
    assert {t.name: (t.slots, t.attributes) for t in targets} == expect
    # sysid's modifiers write them into the spec it compiles
    spec = PL.sysid_trials(pb, x0)[0].spec
    for k, t in enumerate(targets):
        PL.write_target(spec, t, 1.5 * x0[k])
    m = spec.compile()
    numeric = m.numeric_data[m.numeric_adr[m.numeric(engine.PARAMS_FIELD).id]:]
    for k, t in enumerate(targets):
        for s in t.slots:
            assert numeric[s] == pytest.approx(1.5 * x0[k])
        for _, j in t.attributes:
            assert m.dof_damping[m.joint(j).dofadr[0]] == pytest.approx(1.5 * x0[k])


def test_plugin_spec_compiles_to_the_native_engines_model(plugin_problem):
    """sysid's MjSpec == engine.native_model + write_native_params: same fields, same rollout bit for bit."""
    import jax

    from coexos_id.model import params
    from coexos_id.physics.native import engine
    _, sim, _, pb, _, x0, _ = plugin_problem
    tr = jax.tree.map(lambda a: np.asarray(a[1]), pb.batch)
    base = params.with_values(tr.base, pb.layout.trial_names(), x0, np)
    native = engine.write_native_params(engine.native_model("right", sim.dt), base, tr.cond, pb.sim_config)
    trial = PL.sysid_trials(pb, x0)[1]
    m = trial.spec.compile()
    for f in ("body_mass", "body_inertia", "body_pos", "body_ipos", "site_pos", "dof_damping", "dof_armature",
              "numeric_data"):
        np.testing.assert_array_equal(getattr(m, f), getattr(native, f), err_msg=f)
    torque, _ = engine.sensor_slices(m)
    _, y_sysid = engine.rollout_batch(m, trial.initial_state, trial.ctrl[None, :-1], nthread=1)
    _, y_native = engine.rollout_batch(native, trial.initial_state, trial.ctrl[None, :-1], nthread=1)
    np.testing.assert_array_equal(y_sysid[..., torque], y_native[..., engine.sensor_slices(native)[0]])


def test_plugin_sysid_residual_is_the_fits(plugin_problem):
    """mujoco.sysid's residual (modify_residual) at the start and at the truth == FitProblem.evaluate's."""
    pytest.importorskip("absl")
    import plugin_fits as PF

    from coexos_id.identify import residuals
    _, _, _, pb, targets, x0, x_truth = plugin_problem
    pd, residual_fn, counts = PF.sysid_problem(PL.sysid_trials(pb, x0), targets, x0, x_truth, nthread=1)
    for x in (x0, x_truth):
        r_sysid = np.concatenate(residual_fn(np.array(x), pd)[0])
        r_fit = pb.evaluate(residuals.to_unconstrained(x, pb.lo, pb.hi))[0]
        np.testing.assert_allclose(r_sysid, r_fit, rtol=0, atol=1e-8 * np.max(np.abs(r_fit)))
    assert counts["rollouts"] == 2 * len(pb.trials)
