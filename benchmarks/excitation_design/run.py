"""Designed session against the paper's protocol, fitted to fresh synthetic patients (issue 21).

For each seed a patient is drawn from the prior (the population's spread around the defaults:
``design.prior.population_prior``), both sessions are simulated at that patient on the native engine
and logged through the sensor models (noise, torque-sensor biases, draw-wire gains, channel delays:
``experiments/sensors.py``), and each is fitted with the same recipe (``recipe.toml``: the
new-patient recipe without its consider table, the synthetic set-up being exact), MAP with the same
prior.  Printed side by side per seed: the worst and the mean relative 95 % interval width of the
patient's parameters, their ratios, and whether each interval covers the truth; then the medians,
the coverage and the controller's task check of every trial of both sessions.

    .venv/bin/python benchmarks/excitation_design/run.py                    # design, then 6 seeds
    .venv/bin/python benchmarks/excitation_design/run.py --session s.toml   # a session designed before
    .venv/bin/python benchmarks/excitation_design/run.py --seeds 1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from machine_info import describe  # noqa: E402
RECIPE = Path(__file__).with_name("recipe.toml")
GOALS = {"worst_ratio": 3.0, "mean_ratio": 2.0, "coverage": 0.90}


def simulate_trials(session, truth, sim, rng):
    """Every trial of ``session`` at ``truth``, logged at 100 Hz through the sensor models."""
    from coexos_id.data import trialio
    from coexos_id.experiments import protocol, sensors
    from coexos_id.identify.prepare import RawTrial
    from coexos_id.physics import backend
    from coexos_id.physics.forces import default_sim_config
    out = []
    for t in session.trials:
        q, qd, _ = protocol.reference(t, sim.dt)
        traj = backend.rollout(sim, truth, t.condition(), q, qd, default_sim_config(), "native")
        qa = traj.qpos[:, list(sim.idx.active_qpos)]
        d = traj.qpos[:, list(sim.idx.slider_qpos)][:, :3]
        m = sensors.measure(traj.time_s, qa, traj.q_ref, traj.torque_sensor_nm, d, 100.0, rng)
        cols = {trialio.TIME: m.time_s}
        for i, c in enumerate(trialio.ANGLES):
            cols[c] = m.angles_rad[:, i]
        for i, c in enumerate(trialio.TORQUES):
            cols[c] = m.torques_nm[:, i]
        for i, c in enumerate(trialio.DISPLACEMENTS):
            cols[c] = m.d_m[:, i]
        cond = t.condition()
        out.append(RawTrial(t.id, "patient", cols, np.asarray(cond.lock), np.asarray(cond.strapped), t.experiment))
    return out


def fit_session(session, truth, names, prior, prior_std, cfg, sim, rng) -> dict:
    from coexos_id.identify.run import run_fit
    trials = simulate_trials(session, truth, sim, rng)
    t0 = time.perf_counter()
    res = run_fit(trials, cfg, prior=prior, prior_std=prior_std, participant_only=True, sim=sim, progress=False)
    labels = res.layout.labels()
    idx = [labels.index(f"patient/{n}") for n in names]
    from coexos_id.model import params
    tf = params.to_flat(truth)
    x_true = np.array([tf[n] for n in names])
    lo, hi = res.ci95[0][idx], res.ci95[1][idx]
    return {"width": ((hi - lo) / x_true).tolist(), "covered": ((lo <= x_true) & (x_true <= hi)).tolist(),
            "error": ((res.x[idx] - x_true) / x_true).tolist(), "iterations": res.iterations,
            "converged": bool(res.converged), "fit_s": time.perf_counter() - t0,
            "chi2_ratio": res.chi_square.get("ratio")}


def task_check(session, prior) -> dict:
    from coexos_id.control import task_check as tc
    from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
    profile = load_profile(DEFAULT_PROFILE)
    return {t.id: tc.task_problems(profile, t, prior) for t in session.trials}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--budget", type=float, default=60.0)
    ap.add_argument("--objective", default="A", choices=("D", "A", "E"))
    ap.add_argument("--session", type=Path, help="a designed session (default: design it here)")
    ap.add_argument("--save-session", type=Path, help="write the designed session here")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)
    from coexos_id.design import prior as dprior
    from coexos_id.design.run import design_session, prior_draws
    from coexos_id.experiments import session_plan
    from coexos_id.identify.config import PARTICIPANT_PREFIXES, FitConfig, select_names
    from coexos_id.physics.sim import Simulator
    cfg = FitConfig.load(RECIPE)
    names = select_names(cfg.participant, PARTICIPANT_PREFIXES, "participant")
    prior, prior_std = dprior.population_prior(names)
    print(f"machine: {describe()}")
    t0 = time.perf_counter()
    if args.session:
        designed = session_plan.load_session(args.session)
    else:
        d = design_session(prior, prior_std, cfg, budget_s=args.budget, objective=args.objective,
                           progress=lambda line: print("design:", line, flush=True))
        designed = d.session
        wd, wp = d.designed.relative_width95, d.protocol.relative_width95
        print(f"design: predicted worst width {wd.max():.3f} vs paper {wp.max():.3f} (x{wp.max() / wd.max():.2f}), "
              f"mean {wd.mean():.3f} vs {wp.mean():.3f} (x{wp.mean() / wd.mean():.2f}); left out: "
              + "; ".join(f"{k}: {v[0]}" for k, v in d.refused.items()))
        print(f"design: {d.wall_time_s:.0f} s, expected {args.objective} criterion {d.criterion_designed:.4g} "
              f"(paper's protocol {d.criterion_protocol:.4g})")
        if args.save_session:
            session_plan.write_session(args.save_session, designed)
    paper = session_plan.paper_protocol(args.budget)
    print(f"designed: {designed.duration_s:.1f} s: {[t.id for t in designed.trials]}")
    print(f"paper:    {paper.duration_s:.1f} s: {[t.id for t in paper.trials]}")
    checks = {"designed": task_check(designed, prior), "paper": task_check(paper, prior)}
    for k, v in checks.items():
        bad = {t: p for t, p in v.items() if p}
        print(f"task check ({k}): {len(v) - len(bad)} of {len(v)} trials within the profile's limits"
              + "".join(f"\n  {t}: {p}" for t, p in bad.items()))
    sim = Simulator("right", "male", cfg.substeps, timestep=cfg.timestep_s)
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        truth = prior_draws(prior, prior_std, names, 2, seed=seed)[1]
        row = {"seed": seed}
        for key, sess in (("designed", designed), ("paper", paper)):
            row[key] = fit_session(sess, truth, names, prior, prior_std, cfg, sim, np.random.default_rng(seed * 7 + 1))
        wd, wp = np.array(row["designed"]["width"]), np.array(row["paper"]["width"])
        row["worst_ratio"], row["mean_ratio"] = float(wp.max() / wd.max()), float(wp.mean() / wd.mean())
        rows.append(row)
        if args.json:                       # after every seed: a run cut short keeps what it measured
            args.json.write_text(json.dumps({"machine": describe(), "rows": rows, "names": list(names),
                                             "session": session_plan.session_document(designed)}, indent=1))
        print(f"seed {seed}: worst width designed {wd.max():.3f} paper {wp.max():.3f} (x{row['worst_ratio']:.2f}); "
              f"mean {wd.mean():.3f} vs {wp.mean():.3f} (x{row['mean_ratio']:.2f}); covered "
              f"{sum(row['designed']['covered'])}/{len(names)} vs {sum(row['paper']['covered'])}/{len(names)}; "
              f"fits {row['designed']['fit_s']:.0f} s / {row['paper']['fit_s']:.0f} s "
              f"({row['designed']['iterations']}/{row['paper']['iterations']} iterations)", flush=True)
    if not rows:
        return 0
    summary = _summary(rows, names, checks)
    print(json.dumps(summary, indent=1))
    print(f"total {time.perf_counter() - t0:.0f} s; machine now: {describe()}")
    if args.json:
        args.json.write_text(json.dumps({"machine": describe(), "rows": rows, "summary": summary,
                                         "names": list(names), "session": session_plan.session_document(designed)},
                                        indent=1))
    return 0


def _summary(rows, names, checks) -> dict:
    med = lambda k: float(np.median([r[k] for r in rows]))
    cov = lambda key: (int(sum(sum(r[key]["covered"]) for r in rows)), len(rows) * len(names))
    per_param = {n: {"designed": float(np.median([r["designed"]["width"][j] for r in rows])),
                     "paper": float(np.median([r["paper"]["width"][j] for r in rows]))} for j, n in enumerate(names)}
    out = {"seeds": len(rows), "median_worst_ratio": med("worst_ratio"), "median_mean_ratio": med("mean_ratio"),
           "coverage_designed": cov("designed"), "coverage_paper": cov("paper"),
           "task_check_problems": {k: sum(len(p) for p in v.values()) for k, v in checks.items()},
           "median_width_by_parameter": per_param}
    out["goals_met"] = {"worst_ratio": out["median_worst_ratio"] >= GOALS["worst_ratio"],
                        "mean_ratio": out["median_mean_ratio"] >= GOALS["mean_ratio"],
                        "coverage": all(c / max(n, 1) >= GOALS["coverage"] for c, n in
                                        (out["coverage_designed"], out["coverage_paper"])),
                        "task_check": out["task_check_problems"]["designed"] == 0}
    return out


if __name__ == "__main__":
    raise SystemExit(main())
