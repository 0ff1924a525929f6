"""Force laws of coexos_id.physics.forces on their own: shapes, signs, limits, and strict broadcasting."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coexos_id.model.params import HYSTERESIS_THRESHOLDS_M
from coexos_id.physics import forces as physics

THR = jnp.asarray(HYSTERESIS_THRESHOLDS_M)


def _drive_play(u, smoothing=0.1, eps=1e-7):
    slip = jnp.zeros(THR.shape)
    out = []
    for du in np.diff(u, prepend=0.0):
        slip = physics.play_update(slip, jnp.asarray(du), THR, smoothing, eps)
        out.append(slip)
    return np.asarray(out)


def test_play_operator_is_elastic_below_threshold_and_saturates_above():
    u = np.linspace(0, 0.03, 3001)          # 30 mm in 10 um increments
    slip = _drive_play(u)
    small = u < 0.2e-3
    np.testing.assert_allclose(slip[small, 0], u[small], rtol=1e-3)   # 0.5 mm element still elastic at 0.2 mm
    np.testing.assert_allclose(slip[-1], THR, rtol=0.1)              # every element saturated at its threshold
    assert np.all(slip <= 1.1 * np.asarray(THR) + 1e-15)             # and never beyond r + s


def test_play_operator_does_not_creep_at_rest():
    slip = _drive_play(np.concatenate([np.linspace(0, 0.02, 2001), np.full(5000, 0.02)]))
    np.testing.assert_array_equal(slip[-1], slip[2000])


def test_play_operator_is_rate_independent():
    # The same path in 10 um or 2 um steps gives the same loop.
    path = lambda n: np.concatenate([np.linspace(0, 0.01, n), np.linspace(0.01, -0.01, 2 * n)])
    coarse, fine = _drive_play(path(1001)), _drive_play(path(5001))
    np.testing.assert_allclose(coarse[-1], fine[-1], atol=2e-5)


def test_play_operator_has_a_hysteresis_loop():
    u = np.concatenate([np.linspace(0, 0.01, 1001), np.linspace(0.01, 0, 1001)])
    force = _drive_play(u) @ np.full(THR.shape, 100.0)
    up, down = force[:1001], force[1001:][::-1]
    assert np.max(up - down) > 0.5        # N: unloading runs below loading (energy dissipated)
    assert abs(force[-1]) > 0.5           # residual force back at the origin: plastic memory


def test_friction_opposes_motion_and_its_slope_is_safe():
    v = jnp.linspace(-0.05, 0.05, 201)
    f, slope = physics.smooth_friction(v, 2.0, 1.0, 1e-3, 5e-3)
    assert np.all(np.asarray(f * v) <= 0)
    assert np.all(np.asarray(slope) >= 0)
    assert 2.0 + 0.5 * 1.0 < float(jnp.max(jnp.abs(f))) <= 3.0               # breakaway above Coulomb
    assert float(f[-1]) == pytest.approx(-2.0, rel=1e-3)                     # Coulomb far from zero


def test_end_stop_is_silent_inside_the_range_and_c1():
    q = jnp.linspace(-0.01, 0.13, 1401)
    f = physics.end_stop_force(q, 0.0, 0.12, 1e5, 1e-3)
    inside = (q >= 0) & (q <= 0.12)
    assert np.all(np.asarray(f[inside]) == 0)
    assert float(f[0]) > 0 and float(f[-1]) < 0
    df = jax.vmap(jax.grad(lambda x: physics.end_stop_force(x, 0.0, 0.12, 1e5, 1e-3)))(q)
    assert np.max(np.abs(np.diff(np.asarray(df)))) < 1e5 * 0.01 / 1e-3 * 1.01   # no jump in the slope


def test_girdle_pulls_towards_eq5():
    from coexos_id.model import kinematics
    # humerus elevated 90 deg in the sagittal plane: distal axis (-z of the body frame) points forward (+y)
    rot = jnp.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    assert float(physics.humeral_elevation_rad(rot)) == pytest.approx(np.pi / 2, abs=1e-5)
    target = kinematics.gh_displacement_m(jnp.pi / 2, 0.18)
    np.testing.assert_allclose(physics.girdle_force(target, rot, 0.18, 2e4), 0.0, atol=1e-3)
    f = physics.girdle_force(jnp.zeros(3), rot, 0.18, 2e4)
    assert float(f[2]) > 0    # the GH is pulled up when the arm is raised


def test_generalized_forces_under_strict_rank_promotion(sim, default_params, sim_config):
    """Our maths has no implicit broadcasting (checked like equinox does)."""
    from coexos_id.experiments import protocol
    from c_reference import ReferenceSimulator
    spec = protocol.experiment("III")
    ref = ReferenceSimulator(sim, default_params, spec.condition(), sim_config)
    ref.reset(np.zeros(5))
    import mujoco
    mujoco.mj_fwdPosition(ref.m, ref.d)
    snap = ref.snapshot()
    with jax.numpy_rank_promotion("raise"):
        forces, state = physics.generalized_forces(snap, physics.initial_tissue_state(), default_params,
                                                   spec.condition(), jnp.zeros(5), jnp.zeros(5), sim_config,
                                                   sim.layout)
    assert forces.qfrc_applied.shape == (sim.mj.nv,)
    assert state.slip_m.shape == (2, len(HYSTERESIS_THRESHOLDS_M))


def test_sensor_torque_excludes_balance_and_rotor_inertia(default_params):
    dr = default_params.device.drives
    t = physics.sensor_torque_nm(jnp.ones(5), jnp.full(5, 0.1), jnp.full(5, 2.0), dr)
    np.testing.assert_allclose(t, 1.0 - 0.1 * np.asarray(dr.viscous_nm_s_per_rad) - 2.0 * np.asarray(dr.armature_kg_m2))
