"""The fit's own model error, without noise: the residuals at the truth on a noise-free cohort, and the bias
they cause (issue 20).

The bundled cohort's people simulated again with ideal sensors and exact measurements (``simulate-cohort
--ideal-sensors --exact-measurements``: no noise, biases, gains, delays or set-up errors), so that at the
generator's truth every residual of ``fit/default.toml`` is the fit's model error against the generator:
its step, the drives' feed-forward rebuilt from the measured angles and torques, the drives' friction at
the fit's values.  Printed: that error in noise units (sum of squared weighted residuals) by channel and
trial; with ``--bias``, one Gauss-Newton step from the truth (the point a fit of these data reaches) and
each parameter's shift over its standard deviation (the datasheet's noise levels).  A shift of 2 standard
deviations is a 95 % interval that misses by itself, before any noise.

    .venv/bin/python benchmarks/cohort_fit/model_error.py --out /tmp/ideal              # ~1 min on 2 cores
    .venv/bin/python benchmarks/cohort_fit/model_error.py --out /tmp/ideal --bias       # + ~4 min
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
    ap.add_argument("--truth-drives", action="store_true", help="the drives' friction at the generator's values")
    ap.add_argument("--bias", action="store_true", help="one Gauss-Newton step from the truth: the bias")
    args = ap.parse_args(argv)
    cohort = noise_free_cohort(args.out)
    bench.DATASET, bench.TRUTH = cohort / "dataset", cohort / "truth.json"
    from coexos_id import jaxsetup
    cfg = bench.recipe(args.timestep)
    if args.lowpass is not None:
        cfg = dataclasses.replace(cfg, feedforward_torque_lowpass_hz=args.lowpass)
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
    x = at.truth_values(pb, labels)
    u = np.array(to_unconstrained(x, pb.lo, pb.hi))
    print(f"{cohort}: step {cfg.timestep_s * 1e3:g} ms, feed-forward low-pass {cfg.feedforward_torque_lowpass_hz:g} Hz, "
          f"drives' friction {'the truth' if args.truth_drives else 'the fit'}'s")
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
    du = -C @ (J.T @ r)
    print(f"one Gauss-Newton step from the truth: {float(r @ r):.1f} -> {float((r + J @ du) @ (r + J @ du)):.1f}")
    x1 = np.array(to_physical(u + du, pb.lo, pb.hi))
    z = (x1 - x) / (np.sqrt(np.diag(C)) * np.abs(np.asarray(dphys_du(u, pb.lo, pb.hi))))
    truth = bench.truth_by_label(labels)
    rows = sorted((j for j, lab in enumerate(labels) if lab in truth), key=lambda j: -abs(z[j]))
    from scipy.stats import norm
    zz = np.array([z[j] for j in rows])
    expected = float(np.sum(norm.cdf(-1.96 - zz) + norm.cdf(-1.96 + zz)))
    print(f"bias over its standard deviation: |z| > 1.96 for {sum(abs(zz) > 1.96)} of {len(rows)}; with the noise "
          f"added, intervals of the right width would miss {expected:.1f} of them ({0.05 * len(rows):.1f} "
          "without the bias)")
    for j in rows[:12]:
        print(f"  {labels[j]:52s} {100 * (x1[j] - x[j]) / x[j]:+8.3f} %  z {z[j]:+6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
