"""The fit's own model error, without noise: the residuals at the truth on a noise-free cohort, and the bias
they cause (issue 20).

The bundled cohort's people simulated again with ideal sensors and exact measurements (``simulate-cohort
--ideal-sensors --exact-measurements``: no noise, biases, gains, delays or set-up errors), so that at the
generator's truth every residual of ``fit/default.toml`` is the fit's model error against the generator:
its step, the drives' feed-forward rebuilt from the measured angles and torques, the drives' friction at
the fit's values.  Printed: that error in noise units (sum of squared weighted residuals) by channel and
trial; with ``--bias``, one Gauss-Newton step from the truth (the point a fit of these data reaches) and
each parameter's shift over its standard deviation (the datasheet's noise levels).  A shift of 2 standard
deviations is a 95 % interval that misses by itself, before any noise.  With ``--replica SEED`` (and
``--bias``) the same step on the noise-free cohort with white sensor noise and the encoders' quantisation
added (one draw), once in the fitted channels only and once also in what the drives' feed-forward reads:
the sum of z^2 over the parameters (about their number, plus the bias's, if the intervals count all the
noise) tells how much the noise that enters the simulation as an input adds.

    .venv/bin/python benchmarks/cohort_fit/model_error.py --out /tmp/ideal              # ~1 min on 2 cores at 0.5 ms (the recipe is at 0.25 ms since session 20: ~2x)
    .venv/bin/python benchmarks/cohort_fit/model_error.py --out /tmp/ideal --bias       # + ~4 min
    .venv/bin/python benchmarks/cohort_fit/model_error.py --out /tmp/ideal --bias --replica 1  # + ~2 min
    .venv/bin/python benchmarks/cohort_fit/model_error.py --out /tmp/ideal --lowpass 0 --timestep 0.00025
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(HERE))
import at_truth as at  # noqa: E402
import run as bench  # noqa: E402


def noise_free_cohort(out: Path) -> Path:
    """The bundled cohort's generator run again with ideal sensors and exact measurements into ``out``."""
    gen = json.loads(bench.TRUTH.read_text())["generator"]
    if not (out / "truth.json").exists():
        from coexos_id.cli.main import main as cli
        if cli(["simulate-cohort", "--participants", str(gen["participants"]), "--seed", str(gen["seed"]),
                "--protocol", "short", "--timestep", str(gen["timestep_s"]), "--out", str(out), "--ideal-sensors",
                "--exact-measurements"]) != 0:
            raise SystemExit(f"could not simulate the noise-free cohort into {out}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder of the noise-free cohort (made if missing)")
    ap.add_argument("--timestep", type=float, default=None, help="the fit's step [s] (default the recipe's)")
    ap.add_argument("--lowpass", type=float, default=None, help="the feed-forward torque's low-pass [Hz] (0: none)")
    ap.add_argument("--recipe", type=Path, default=None, help="a fit recipe instead of fit/default.toml")
    ap.add_argument("--truth-drives", action="store_true", help="the drives' friction at the generator's values")
    ap.add_argument("--reference", choices=("measured", "logged"), default=None,
                    help="the drives' reference (the recipe's drive_reference by default)")
    ap.add_argument("--bias", action="store_true", help="one Gauss-Newton step from the truth: the bias")
    ap.add_argument("--replica", type=int, default=None, metavar="SEED",
                    help="with --bias: the step with sensor noise added, in the targets and in the feed-forward")
    args = ap.parse_args(argv)
    cohort = noise_free_cohort(args.out)
    bench.DATASET, bench.TRUTH = cohort / "dataset", cohort / "truth.json"
    from coexos_id import jaxsetup
    cfg = bench.recipe(args.timestep, args.recipe)
    if args.lowpass is not None:
        cfg = dataclasses.replace(cfg, feedforward_torque_lowpass_hz=args.lowpass)
    if args.reference is not None:
        cfg = dataclasses.replace(cfg, drive_reference=args.reference)
    jaxsetup.configure(x64=cfg.x64)
    from coexos_id.data import datasets
    from coexos_id.identify import problem
    from coexos_id.identify.residuals import dphys_du, to_physical, to_unconstrained
    from coexos_id.model import params
    base = None
    if args.truth_drives:
        flat = params.to_flat(params.default_params())
        flat.update({n: e["value"] for n, e in json.loads(bench.TRUTH.read_text())["device"]["parameters"].items()
                     if n.startswith("drives.") and n in flat})
        base = params.from_flat(flat, params.default_params())
    trials = problem.raw_trials_from_dataset(datasets.load(bench.DATASET))
    pb = problem.build_problem(trials, cfg, base=base)
    labels, m, n_t = pb.layout.labels(), int(pb.batch.t_meas.shape[1]), len(pb.trials)
    x = bench.truth_values(pb, labels)
    u = np.array(to_unconstrained(x, pb.lo, pb.hi))
    if any(n.startswith("drives.") and n.endswith("coulomb_nm") for n in labels):
        drives = "fitted (here at the truth)"
    else:
        drives = "the truth's" if args.truth_drives else "the fit's"
    ff = f"low-pass {cfg.feedforward_torque_lowpass_hz:g} Hz" if cfg.feedforward else "none"
    print(f"{cohort}: step {cfg.timestep_s * 1e3:g} ms, reference {cfg.drive_reference}, feed-forward {ff}, "
          f"drives' friction {drives}")
    r, J, _ = pb.evaluate(u, jacobian="recipe" if args.bias else None)
    r = np.asarray(r)
    R = at.by_channel(r[: n_t * 8 * m].reshape(n_t, -1), m) ** 2
    print(f"model error at the truth [sum of squares, noise units]: {R.sum():.1f} (the prior's rows "
          f"{float(r[n_t * 8 * m:] @ r[n_t * 8 * m:]):.1f}); by channel:",
          " ".join(f"{c} {v:.1f}" for c, v in zip(at.CHANNELS, R.sum(axis=(0, 1)))))
    print(f"{'trial':22s}" + "".join(f"{c:>8s}" for c in at.CHANNELS))
    for i, tr in enumerate(pb.trials):
        print(f"{tr.trial_id:22s}" + "".join(f"{v:8.1f}" for v in R[i].sum(axis=0)))
    if not args.bias:
        return 0
    J = np.asarray(J)
    C = np.linalg.pinv(J.T @ J, hermitian=True)
    sd = np.sqrt(np.diag(C)) * np.abs(np.asarray(dphys_du(u, pb.lo, pb.hi)))
    truth = bench.truth_by_label(labels)

    def shift(r):
        """One Gauss-Newton step from the truth: the physical values reached, and each shift over its sd."""
        x1 = np.array(to_physical(u - C @ (J.T @ r), pb.lo, pb.hi))
        return x1, (x1 - x) / sd

    x1, z = shift(r)
    r1 = r - J @ (C @ (J.T @ r))
    print(f"one Gauss-Newton step from the truth: {float(r @ r):.1f} -> {float(r1 @ r1):.1f}")
    rows = sorted((j for j, lab in enumerate(labels) if lab in truth), key=lambda j: -abs(z[j]))
    from scipy.stats import norm
    zz = np.array([z[j] for j in rows])
    expected = float(np.sum(norm.cdf(-1.96 - zz) + norm.cdf(-1.96 + zz)))
    print(f"bias over its standard deviation: |z| > 1.96 for {sum(abs(zz) > 1.96)} of {len(rows)}; with the noise "
          f"added, intervals of the right width would miss {expected:.1f} of them ({0.05 * len(rows):.1f} "
          "without the bias)")
    for j in rows[:12]:
        print(f"  {labels[j]:52s} {100 * (x1[j] - x[j]) / x[j]:+8.3f} %  z {z[j]:+6.2f}")
    if args.replica is not None:
        noisy = problem.build_problem(with_noise(trials, args.replica), cfg, base=base, reuse=pb)
        targets_only = dataclasses.replace(pb, batch=dataclasses.replace(
            pb.batch, d_meas=noisy.batch.d_meas, t2_meas=noisy.batch.t2_meas))
        for name, p in (("in the fitted channels only", targets_only), ("also in the feed-forward", noisy)):
            r = np.asarray(p.evaluate(u)[0])
            zz = shift(r)[1][rows]
            print(f"noise (draw {args.replica}) {name:28s}: chi^2 at the truth {float(r @ r):9.1f}; sum of z^2 "
                  f"{float(zz @ zz):6.1f} over {len(rows)}; |z| > 1.96 for {int(np.sum(np.abs(zz) > 1.96))}")
    return 0


def with_noise(trials, seed: int):
    """The trials with the sensors' white noise (``SensorModel``'s levels) and the encoders' quantisation."""
    from coexos_id.experiments import sensors
    spec, rng = sensors.SensorModel(), np.random.default_rng(seed)
    out = []
    for tr in trials:
        c = dict(tr.columns)
        for k in c:
            if k.startswith("torque_"):
                c[k] = c[k] + rng.normal(0.0, spec.torque.noise_sd_nm, c[k].shape)
            elif k in ("d1_m", "d2_m", "d3_m"):
                c[k] = c[k] + rng.normal(0.0, spec.draw_wire.noise_sd_m, c[k].shape)
            elif k.startswith("angle_"):
                c[k] = sensors.quantize(c[k], spec.encoder.lsb_rad)
        out.append(dataclasses.replace(tr, columns=c))
    return out


if __name__ == "__main__":
    sys.exit(main())
