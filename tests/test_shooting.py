"""Multiple shooting (coexos_id/identify/shooting.py): exact segmentation, a right Jacobian, the same optimum.

On a 1 s slice of Experiment III at the fit's 1 ms step (1,000 steps, 100 samples), in 3 segments.
"""

import dataclasses

import jax
import numpy as np
import pytest
from test_fit import (
    FITTED_DEVICE,
    FITTED_PARTICIPANT,
    NOISE_D,
    NOISE_T,
    _trials,
    _truth,
)

from coexos_id.identify import problem, shooting
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.run import run_fit

N_SEG = 3


def _cfg(**kw):
    return FitConfig(device=FITTED_DEVICE, participant=FITTED_PARTICIPANT, fit_offsets=False,
                             displacement_noise_m=NOISE_D, torque_noise_nm=NOISE_T, timestep_s=0.001,
                             substeps=10, jacobian="fd", **kw)


@pytest.fixture(scope="module")
def slice_problem(fit_sim):
    raw = _trials(fit_sim, _truth(), ("III",), seed=11)[0]
    raw = dataclasses.replace(raw, columns={k: v[:100] for k, v in raw.columns.items()})
    return raw, problem.build_problem([raw], _cfg(), sim=fit_sim)


@pytest.fixture(scope="module")
def lifted(slice_problem):
    _, pb = slice_problem
    return shooting.lift(pb, pb.u0, N_SEG, pb.fd_step)


def test_segments_from_the_continuous_states_are_single_shooting(slice_problem, fit_sim):
    """Started where one continuous rollout passes, the segments reproduce it: same residuals, no defects."""
    _, pb = slice_problem
    seg = shooting.Segmentation.of(fit_sim, int(pb.batch.q_ref.shape[1]), N_SEG)
    residual, starts = shooting.make_segment_functions(fit_sim, pb.layout, pb.sim_config, seg)
    trial = jax.tree.map(lambda x: x[0], pb.batch)
    u = pb.u0[pb.layout.trial_columns(0)]
    Z = jax.jit(starts)(u, trial)
    r_ms, z_end = jax.jit(residual)(u, Z, trial)
    r_ss = pb.evaluate(pb.u0)[0]
    scale = fit_sim.state_scale()
    print("max |r_ms - r_ss|", np.abs(np.asarray(r_ms) - r_ss).max(), "max defect / scale",
          np.abs((np.asarray(z_end) - np.asarray(Z)) / scale).max())
    np.testing.assert_allclose(np.asarray(r_ms), r_ss, atol=1e-7)
    np.testing.assert_allclose(np.asarray(z_end), np.asarray(Z), atol=1e-10)
    # ... and a segment started elsewhere shows it: a 1 mm offset of the P3 slider at a segment start.
    Zb = np.asarray(Z).copy()
    Zb[0, fit_sim.idx.slider_qpos[2]] += 1e-3
    r_b, _ = jax.jit(residual)(u, Zb, trial)
    assert np.abs(np.asarray(r_b) - r_ss).max() > 1.0


def test_lifted_jacobian_predicts_a_small_step(lifted):
    """r(w + dw) = r(w) + J dw to second order, for a step in the parameters and in every segment start."""
    rng = np.random.default_rng(5)
    r0, J = lifted.evaluate(lifted.w0, True)
    dw = 1e-3 * rng.standard_normal(lifted.w0.size)
    lin_err = []
    for scale in (1.0, 0.5):
        r1, _ = lifted.evaluate(lifted.w0 + scale * dw, False)
        lin_err.append(np.linalg.norm(r1 - r0 - J @ (scale * dw)) / np.linalg.norm(r1 - r0))
    print("relative linearisation error at dw and dw/2:", lin_err)
    assert lin_err[0] < 0.05
    assert lin_err[1] < 0.6 * lin_err[0] + 1e-4      # the error shrinks like a second-order term
    # The state columns carry weight: zeroing them spoils the prediction.
    Jp = J.copy()
    Jp[:, lifted.n_u:] = 0.0
    r1, _ = lifted.evaluate(lifted.w0 + dw, False)
    assert np.linalg.norm(r1 - r0 - Jp @ dw) > 5 * np.linalg.norm(r1 - r0 - J @ dw)


def test_multiple_shooting_gets_lower_than_single_shooting(slice_problem, fit_sim):
    """From the same start, a fit with a multiple-shooting stage ends at least as low as single shooting.

    On this slice (the first second: settle and the start of the ramp, little to inform the P3
    spring) single shooting creeps to cost 535.1 in 6 iterations (P3 stiffness 6.6 N/m); after the
    stage, started from the measured d1-d3, 6 iterations reach 430.8 (P3 stiffness 10.6 N/m; noise
    floor about 390; measured 2026-12-15, session 6: the drives without gear friction.  Session 5,
    with it: 1,581.7 against 1,523.2).
    """
    raw, _ = slice_problem
    out = {}
    for n_seg in (1, N_SEG):
        out[n_seg] = run_fit([raw], _cfg(max_iterations=6, shooting_segments=n_seg,
                                                 shooting_iterations=6), progress=False, sim=fit_sim)
    ss, ms = out[1], out[N_SEG]
    info = ms.uncertainty["multiple_shooting"]
    print("single", ss.x, ss.cost_history[-1], "multiple", ms.x, ms.cost_history[-1], info)
    assert "multiple_shooting" not in ss.uncertainty
    assert info["iterations"] >= 1 and np.all(np.diff(info["cost_history"]) < 0)
    assert info["cost_history"][-1] < 0.1 * info["cost_history"][0]     # the defects close
    assert np.isfinite(info["max_defect_in_scale_units"])
    assert ms.cost_history[-1] <= ss.cost_history[-1] * (1 + 1e-6)
    assert np.all(np.isfinite(ms.x)) and np.all(np.diag(ms.cov_u) > 0)


def test_bad_segment_counts_are_refused(slice_problem, fit_sim, tmp_path):
    raw, _ = slice_problem
    with pytest.raises(FitError, match="fewer than 2 samples"):
        run_fit([raw], _cfg(shooting_segments=80, max_iterations=1), progress=False, sim=fit_sim)
    bad = tmp_path / "bad.toml"
    bad.write_text("[fit]\nshooting_segments = 0\n")
    with pytest.raises(FitError, match=r"bad.toml: \[fit\] shooting_segments: 0: must be >= 1"):
        FitConfig.load(bad)
