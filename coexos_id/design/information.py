"""What a trial would tell the fit: its predicted Fisher information on the patient's parameters.

For a candidate trial and a parameter set ``truth`` (the prior, or a draw from it) the trial is
simulated noise-free on the native engine, set up exactly as the fit sets up a measured trial
(``identify.problem.build_problem``: the drives' feed-forward, the sensors' weights, the torque
offsets profiled out, the channel delays as per-trial unknowns), and the fit's own Jacobian (central
differences on the native engine) is taken at the truth.  With the residuals weighted by the noise
levels, ``J^T J`` is the Gauss-Newton information; the per-trial unknowns (delays) are eliminated
by their Schur complement, so what is left is what the trial adds to the patient's parameters.

Parameters are relative (``d/d ln x``): a covariance ``C`` of them has ``sqrt(C_jj)`` = the relative
standard deviation of parameter ``j``, and the 95 % interval's relative width is ``2 * 1.96 * sqrt(C_jj)``.
Trials are independent (each starts at rest and has its own sensor offsets and delays), so the
information of a session is the sum of its trials' and the prior's.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from coexos_id.experiments import protocol
from coexos_id.experiments import simulate as experiments
from coexos_id.identify import problem, residuals
from coexos_id.identify.config import FitConfig
from coexos_id.model import params
from coexos_id.physics import backend
from coexos_id.physics.forces import default_sim_config
from coexos_id.physics.sim import Simulator

Z95 = 1.959964
PATIENT = "patient"


def relative_prior_precision(names: tuple[str, ...], prior: params.Params, prior_std: dict[str, float]) -> np.ndarray:
    """Diagonal prior information of the relative parameters: ``(x / std)^2`` (0 where the prior has none)."""
    flat = params.to_flat(prior)
    return np.array([(abs(flat[n]) / prior_std[n]) ** 2 if prior_std.get(n) else 0.0 for n in names])


def raw_trial(trial, truth: params.Params, sim: Simulator) -> problem.RawTrial:
    """``trial`` simulated noise-free at ``truth`` (native engine), as the fit reads a measured trial."""
    q, qd, _ = protocol.reference(trial, sim.dt)
    traj = backend.rollout(sim, truth, trial.condition(), q, qd, default_sim_config(), "native")
    if not np.isfinite(traj.qpos).all():
        raise FloatingPointError(f"trial {trial.id}: the simulation diverged at the prior's parameters")
    cond = trial.condition()
    return problem.RawTrial(trial.id, PATIENT, experiments.trial_columns(sim, traj), np.asarray(cond.lock),
                            np.asarray(cond.strapped), trial.experiment)


def schur(A: np.ndarray, n_keep: int) -> np.ndarray:
    """Information of the first ``n_keep`` unknowns with the others eliminated (profiled)."""
    if A.shape[0] == n_keep:
        return A
    App, Apn, Ann = A[:n_keep, :n_keep], A[:n_keep, n_keep:], A[n_keep:, n_keep:]
    return App - Apn @ np.linalg.pinv(Ann, rcond=1e-12) @ Apn.T


def trial_information(trials, truth: params.Params, cfg: FitConfig, sim: Simulator,
                      progress=None) -> list[np.ndarray]:
    """Each trial's information (n, n) on the recipe's participant parameters at ``truth`` (relative).

    Trials of similar length are the lanes of one batched Jacobian (the native engine runs them on
    every core; a batch is padded to its longest trial)."""
    order = sorted(range(len(trials)), key=lambda i: trials[i].duration_s)
    groups, out = [], [None] * len(trials)
    for i in order:
        if groups and trials[i].duration_s <= 1.25 * trials[groups[-1][0]].duration_s and len(groups[-1]) < 8:
            groups[-1].append(i)
        else:
            groups.append([i])
    for g in groups:
        for i, info in zip(g, _batch_information([trials[i] for i in g], truth, cfg, sim)):
            out[i] = info
        if progress:
            progress(len(g))
    return out


def _batch_information(trials, truth: params.Params, cfg: FitConfig, sim: Simulator) -> list[np.ndarray]:
    raws = [raw_trial(t, truth, sim) for t in trials]
    pb = problem.build_problem(raws, cfg, base=truth, participant_only=True, sim=sim)
    lay = pb.layout
    cols = [lay.trial_columns(i) for i in range(len(raws))]
    U = np.stack([pb.u0[c] for c in cols])
    J_t = np.asarray(pb.jacobians_fn(U, pb.batch))            # (n_trials, rows, k), d r / d u
    n = lay.n_participant
    x = np.asarray(residuals.to_physical(pb.u0, pb.lo, pb.hi))
    dxdu = np.asarray(residuals.dphys_du(pb.u0, pb.lo, pb.hi))
    out = []
    for i, c in enumerate(cols):
        J = J_t[i].copy()
        J[:, :n] *= (x[c[:n]] / dxdu[c[:n]])[None, :]           # d r / d ln x
        out.append(schur(J.T @ J, n))
    return out


# A trial whose information changes by more than this factor when the central-difference step is
# divided by SMOOTHNESS_STEP_DIVISOR is not informative the way Gauss-Newton assumes: its sensitivity
# comes from the sliders' stick-slip switching (a breakaway earlier or later), which moves with the
# step, and a fit of it stops in one of many local minima with intervals that miss (measured:
# benchmarks/excitation_design/README.md, "Smoothness").
SMOOTHNESS_FACTOR = 2.0
SMOOTHNESS_STEP_DIVISOR = 3.0


def step_sensitivity(info_h: np.ndarray, info_small: np.ndarray, rel_floor: float = 1e-6) -> float:
    """The largest factor by which a parameter's information (``sqrt(F_jj)``) changes between two
    difference steps (parameters with next to no information are left out)."""
    a, b = np.sqrt(np.clip(np.diag(info_h), 0, None)), np.sqrt(np.clip(np.diag(info_small), 0, None))
    big = np.maximum(a, b) > rel_floor * max(a.max(), b.max(), 1e-300)
    if not big.any():
        return 1.0
    r = np.maximum(a[big], 1e-300) / np.maximum(b[big], 1e-300)
    return float(np.exp(np.abs(np.log(r)).max()))


@dataclasses.dataclass(frozen=True)
class Prediction:
    """The predicted covariance of a session's relative parameters, and what it says."""
    names: tuple[str, ...]
    covariance: np.ndarray         # (n, n), relative

    @property
    def relative_sd(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    @property
    def relative_width95(self) -> np.ndarray:
        """Width of each 95 % interval over the value (2 * 1.96 * relative sd)."""
        return 2 * Z95 * self.relative_sd

    def weak_directions(self, top: int = 3, count: int = 3) -> list[dict]:
        """The least informed combinations: eigenvectors of the covariance with the largest variance."""
        w, V = np.linalg.eigh(self.covariance)
        out = []
        for k in np.argsort(w)[::-1][:count]:
            v = V[:, k]
            lead = np.argsort(-np.abs(v))[:top]
            out.append({"relative_sd": float(np.sqrt(max(w[k], 0.0))),
                        "combination": [{"name": self.names[j], "weight": float(v[j])} for j in lead]})
        return out


def predict(infos, prior_precision: np.ndarray, names: tuple[str, ...]) -> Prediction:
    """The covariance of a session of trials whose informations are ``infos``, with the prior."""
    F = np.diag(prior_precision) + sum(infos, np.zeros((len(names), len(names))))
    return Prediction(names, np.linalg.pinv(F, rcond=1e-14, hermitian=True))


CRITERIA = ("D", "A", "E")


def criterion(F: np.ndarray, objective: str) -> float:
    """The design criterion of information ``F`` (smaller is better): D: log det of the covariance,
    A: mean relative variance, E: largest relative variance of any combination."""
    w = np.linalg.eigvalsh(F)
    w = np.clip(w, 1e-12 * max(w.max(), 1e-300), None)
    if objective == "D":
        return float(-np.sum(np.log(w)))
    if objective == "A":
        return float(np.mean(1.0 / w))
    if objective == "E":
        return float(1.0 / w.min())
    raise ValueError(f"objective must be one of {CRITERIA}, got {objective!r}")
