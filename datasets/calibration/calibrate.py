"""Calibrate the default parameter set to the figures the paper reports (issue 3, item 5).

Targets (Zhang et al. 2018, §5):
  * Experiment I, 90 deg plane: maximum d3 of 95 mm on elevation; P3 nearly still from 45 to
    80 deg, moving quickly from 80 to 120 deg; the descent lags the ascent (hysteresis).
  * Experiment IV, 90 deg plane, alpha = 180 deg: the effective R2 torque (loaded minus
    unloaded) is 41.3 % lower with the passive joints released than locked.

Method: a scrambled Sobol design over the parameters below (bounds around physically plausible
values), every sample simulated in Experiment I and in Experiment IV locked/released/unloaded
by one vmapped MJX program, metrics computed on the device; then a second, narrower design
around the best sample.  Prints the best samples; the chosen values are written into
``coexos_id/model/params.py::default_params`` by hand, with this script's output recorded in
``datasets/calibration/README.md``.

Usage:  python datasets/calibration/calibrate.py --samples 4096 [--rounds 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import qmc

# name -> (lo, hi) of the first design; log-uniform where the range spans a decade or more
SPACE = {
    "sliders.P3.stiffness_n_per_m": (20.0, 600.0),
    "sliders.P3.preload_n": (-5.0, 25.0),
    "sliders.P3.coulomb_n": (0.5, 12.0),
    "sliders.P1.stiffness_n_per_m": (100.0, 3000.0),
    "sliders.P2.stiffness_n_per_m": (100.0, 3000.0),
    "sliders.P4.stiffness_n_per_m": (20.0, 600.0),
    "tissue.upper_arm.radial_stiffness_n_per_m": (2100.0, 4500.0),
    "tissue.forearm.radial_stiffness_n_per_m": (2100.0, 4500.0),
    "tissue.upper_arm.elastic_n_per_m": (50.0, 2000.0),
    "tissue.upper_arm.tilt_nm_per_rad": (1.0, 30.0),
    "shoulder.girdle_stiffness_n_per_m": (3e3, 8e4),
    "hysteresis_scale": (0.2, 5.0),          # multiplies both cuffs' Maxwell-slip weights
}
LOG = {k for k, (a, b) in SPACE.items() if b / a >= 10}
# --wide: what else could make locking the passive joints cost R2 torque (beyond the literature's
# 4.5 N/mm radial stiffness where marked)
WIDE = {
    "tissue.upper_arm.radial_stiffness_n_per_m": (2100.0, 2e4),
    "tissue.forearm.radial_stiffness_n_per_m": (2100.0, 2e4),
    "tissue.upper_arm.tilt_nm_per_rad": (1.0, 200.0),
    "tissue.forearm.tilt_nm_per_rad": (1.0, 200.0),
    "tissue.forearm.elastic_n_per_m": (50.0, 5000.0),
    "shoulder.girdle_stiffness_n_per_m": (3e3, 1e5),
    "shoulder.l0_m": (0.15, 0.22),
    "geometry.d0_m": (0.005, 0.06),
}
TARGET_D3_MM, TARGET_DROP = 95.0, 41.3


def sample(space, n, seed, centre=None, shrink=1.0):
    sob = qmc.Sobol(len(space), scramble=True, seed=seed).random(n)
    out = {}
    for j, (k, (a, b)) in enumerate(space.items()):
        if centre is not None:
            c = centre[k]
            if k in LOG:
                w = (np.log(b) - np.log(a)) * shrink / 2
                lo_, hi_ = max(np.log(a), np.log(c) - w), min(np.log(b), np.log(c) + w)
                out[k] = np.exp(lo_ + (hi_ - lo_) * sob[:, j])
            else:
                w = (b - a) * shrink / 2
                lo_, hi_ = max(a, c - w), min(b, c + w)
                out[k] = lo_ + (hi_ - lo_) * sob[:, j]
        elif k in LOG:
            out[k] = np.exp(np.log(a) + (np.log(b) - np.log(a)) * sob[:, j])
        else:
            out[k] = a + (b - a) * sob[:, j]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=4096)
    ap.add_argument("--json", default=None, help="write the best samples here")
    ap.add_argument("--wide", action="store_true", help="also search the space that could drive the R2 drop")
    args = ap.parse_args()

    if args.wide:
        SPACE.update(WIDE)
        LOG.update(k for k, (a, b) in WIDE.items() if a > 0 and b / a >= 10)
    from coexos_id import jaxsetup
    jaxsetup.configure()
    from coexos_id.experiments import protocol
    from coexos_id.model import params as P
    from coexos_id.physics import forces as physics
    from coexos_id.physics.sim import Simulator

    sim = Simulator(substeps=10)
    base = P.default_params()
    cfg = physics.default_sim_config()
    specs = [protocol.experiment("I")] + list(protocol.experiment_iv_set().values())   # I, IV unloaded/locked/released
    q, qd, phase = protocol.reference(specs[0], sim.dt)
    for s in specs[1:]:
        q2, _, _ = protocol.reference(s, sim.dt)
        assert np.allclose(q2, q), "Experiments I and IV must share the reference to share one program"
    conds = jax.tree.map(lambda *x: jnp.stack(x), *[s.condition() for s in specs])
    ph = phase[::sim.substeps][: q.shape[0] // sim.substeps]
    up_idx = np.flatnonzero(ph == 3)
    down_idx = np.flatnonzero(ph == 5)[::-1]
    cycle = jnp.asarray(ph >= 3)
    band = jnp.asarray(ph == 3)
    names = [k for k in SPACE if k != "hysteresis_scale"]
    model_idx = np.array([i for i, k in enumerate(SPACE) if k != "hysteresis_scale"])
    hs_idx = list(SPACE).index("hysteresis_scale")
    w0 = base.participant.tissue.hysteresis_n_per_m
    r2 = sim.idx.active_qpos[1]
    p3 = sim.idx.slider_qpos[2]
    grid = jnp.linspace(50.0, 115.0, 27)

    def metrics(theta):
        p = P.with_values(base, names, theta[model_idx])
        tissue = p.participant.tissue
        p = P.Params(p.device, P.ParticipantParams(
            P.TissueParams(w0 * theta[hs_idx], *[getattr(tissue, f) for f in
                           ("elastic_n_per_m", "viscous_n_s_per_m", "radial_stiffness_n_per_m",
                            "radial_damping_n_s_per_m", "torsion_nm_per_rad", "tilt_nm_per_rad",
                            "rotational_damping_nm_s_per_rad")]),
            p.participant.shoulder, p.participant.arm, p.participant.geometry))
        tr = jax.vmap(sim.rollout, in_axes=(None, 0, None, None, None))(p, conds, q, qd, cfg)
        phi = jnp.degrees(tr.qpos[0, :, r2])
        d3 = tr.qpos[0, :, p3] * 1e3
        d3max = jnp.max(jnp.where(cycle, d3, -jnp.inf))
        in_band = band & (phi >= 45) & (phi <= 80)
        still = jnp.max(jnp.where(in_band, d3, -jnp.inf)) - jnp.min(jnp.where(in_band, d3, jnp.inf))
        asc = jnp.interp(grid, phi[up_idx], d3[up_idx])
        desc = jnp.interp(grid, phi[down_idx], d3[down_idx])
        hyst = jnp.max(desc - asc)
        t2 = tr.torque_sensor_nm[:, :, 1]
        eff_l = jnp.sum(jnp.abs(t2[2] - t2[1]) * cycle) / jnp.sum(cycle)
        eff_r = jnp.sum(jnp.abs(t2[3] - t2[1]) * cycle) / jnp.sum(cycle)
        drop = 100.0 * (1.0 - eff_r / eff_l)
        ok = jnp.all(jnp.isfinite(tr.qpos))
        return jnp.stack([d3max, still, hyst, drop, eff_l, eff_r, ok.astype(d3.dtype)])

    run = jax.jit(jax.vmap(metrics))

    def score(m):
        d3max, still, hyst, drop, _, _, ok = m.T
        s = (((d3max - TARGET_D3_MM) / 5) ** 2 + ((drop - TARGET_DROP) / 5) ** 2
             + (np.maximum(still - 5.0, 0) / 2) ** 2 + (np.maximum(10.0 - hyst, 0) / 5) ** 2)
        return np.where(ok > 0, s, np.inf)

    centre, best_all = None, []
    for rnd in range(args.rounds):
        cand = sample(SPACE, args.samples, args.seed + rnd, centre, shrink=1.0 if rnd == 0 else 0.3 ** rnd)
        theta = np.stack([cand[k] for k in SPACE], axis=1)
        t0 = time.perf_counter()
        ms = []
        for i in range(0, len(theta), args.chunk):
            ms.append(np.asarray(run(jnp.asarray(theta[i:i + args.chunk]))))
        m = np.concatenate(ms)
        sc = score(m)
        dt = time.perf_counter() - t0
        order = np.argsort(sc)[:5]
        print(f"round {rnd}: {len(theta)} samples x 4 trials x {q.shape[0]} steps in {dt:.1f} s "
              f"({4 * len(theta) * q.shape[0] / dt:,.0f} steps/s), finite {int(m[:, -1].sum())}")
        for i in order:
            print(f"  score {sc[i]:.3f}: d3max {m[i,0]:.1f} mm, still45-80 {m[i,1]:.1f} mm, hyst {m[i,2]:.1f} mm, "
                  f"drop {m[i,3]:.1f} % (eff locked {m[i,4]:.2f}, released {m[i,5]:.2f} N*m)")
        centre = {k: float(theta[order[0], j]) for j, k in enumerate(SPACE)}
        best_all.append({"round": rnd, "score": float(sc[order[0]]), "values": centre,
                         "metrics": dict(zip(["d3max_mm", "still_45_80_mm", "hysteresis_mm", "drop_percent",
                                              "effective_locked_nm", "effective_released_nm"],
                                             map(float, m[order[0], :6])))})
    print(json.dumps(best_all[-1], indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(best_all, f, indent=2)


if __name__ == "__main__":
    main()
