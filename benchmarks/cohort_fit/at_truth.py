"""The cohort fit's point against the generator's truth: where the truth's extra chi^2 sits (issue 20).

At a checkpoint of ``run.py`` (``--out DIR`` -> ``DIR/checkpoint.json``), with ``fit/default.toml`` on the
bundled cohort, prints

* Delta chi^2 = chi^2(truth) - chi^2(fit) by channel and trial, the truth being every parameter that
  ``datasets/bundled/truth.json`` has and the trials' channel delays the generator's;
* the fitted channel delays against the generator's;
* the torque channels' chi^2 at the truth against a common shift of every trial's torque delay, with the
  recipe's feed-forward and with the feed-forward of sessions 1-15 (the torque as measured: lagging, noisy).

An exact model with Gaussian noise gives Delta chi^2 of about the number of parameters compared, and the
torque chi^2 smallest at the generator's delays (benchmarks/cohort_fit/README.md, session 15).

    .venv/bin/python benchmarks/cohort_fit/at_truth.py --checkpoint /tmp/cohort/checkpoint.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT.parents[1]))
sys.path.insert(0, str(ROOT))
import run as bench  # noqa: E402

SHIFTS_MS = (-2.0, -1.5, -1.0, -0.5, 0.0, 0.5)
CHANNELS = ("d1", "d2", "d3", "T1", "T2", "T3", "T4", "T5")


def by_channel(r_t: np.ndarray, m: int) -> np.ndarray:
    """Weighted residuals by trial (n, 8 m) -> (n, m, 8): d1-d3 then T1-T5."""
    return np.concatenate([r_t[:, :3 * m].reshape(-1, m, 3), r_t[:, 3 * m:].reshape(-1, m, 5)], axis=2)


VARIANTS = {"the recipe": {},
            "feed-forward from the torque as measured (sessions 1-15)": {"feedforward_torque_delay": False,
                                                                         "feedforward_torque_lowpass_hz": 0.0}}


def build(trials, cfg, checkpoint: Path):
    """The recipe's problem at the checkpoint (the labels it has; the rest at their start values)."""
    from coexos_id.identify import problem
    pb = problem.build_problem(trials, cfg)
    return problem.build_problem(trials, cfg, u_start=bench.mapped_start(checkpoint, pb.layout.labels(), pb.u0)[0],
                                 reuse=pb)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="a checkpoint.json of run.py")
    ap.add_argument("--cohort", type=Path, default=None, help="as run.py's --cohort")
    ap.add_argument("--timestep", type=float, default=None, help="as run.py's --timestep")
    ap.add_argument("--recipe", type=Path, default=None, help="as run.py's --recipe")
    args = ap.parse_args(argv)
    if args.cohort is not None:
        bench.DATASET, bench.TRUTH = args.cohort / "dataset", args.cohort / "truth.json"
    from coexos_id import jaxsetup
    cfg = bench.recipe(args.timestep, args.recipe)
    jaxsetup.configure(x64=cfg.x64)
    from coexos_id.data import datasets
    from coexos_id.identify import problem
    from coexos_id.identify.residuals import to_physical, to_unconstrained
    trials = problem.raw_trials_from_dataset(datasets.load(bench.DATASET))
    pb = build(trials, cfg, args.checkpoint)
    labels, m = pb.layout.labels(), int(pb.batch.t_meas.shape[1])
    x_fit, x_true = np.array(to_physical(pb.u0, pb.lo, pb.hi)), bench.truth_values(pb, labels)
    F = by_channel(pb.evaluate(pb.u0)[2], m)
    T = by_channel(pb.evaluate(np.array(to_unconstrained(x_true, pb.lo, pb.hi)))[2], m)
    d = (T ** 2 - F ** 2).sum(axis=1)
    w = by_channel(np.concatenate([np.asarray(pb.batch.d_weight).reshape(len(pb.trials), -1),
                                   np.asarray(pb.batch.t_weight).reshape(len(pb.trials), -1)], 1), m)
    n = (w > 0).sum(axis=(0, 1))
    print(f"chi^2 at the truth / its expected value (noise only, the recipe's noise levels): "
          f"{(T ** 2).sum() / n.sum():.3f}; by channel:",
          " ".join(f"{c} {v:.3f}" for c, v in zip(CHANNELS, (T ** 2).sum(axis=(0, 1)) / n)))
    print(f"Delta chi^2 (truth - fit): {d.sum():+.1f}; by channel:",
          " ".join(f"{c} {v:+.1f}" for c, v in zip(CHANNELS, d.sum(axis=0))))
    print(f"{'trial':22s}" + "".join(f"{c:>9s}" for c in CHANNELS))
    for i, tr in enumerate(pb.trials):
        print(f"{tr.trial_id:22s}" + "".join(f"{v:+9.1f}" for v in d[i]))
    torque = [j for j, lab in enumerate(labels) if lab.endswith("offset.torque_s")]
    gap = (x_fit[torque] - x_true[torque]) * 1e3
    print(f"torque delays, fitted - generator's: mean {gap.mean():+.3f} ms, sd {gap.std():.3f}, "
          f"range {gap.min():+.3f} .. {gap.max():+.3f}")
    for variant, keys in VARIANTS.items():
        if keys and not cfg.feedforward:          # a logged reference reads no torque: the recipe's only
            continue
        pa = build(trials, dataclasses.replace(cfg, **keys), args.checkpoint) if keys else pb
        chi = []
        for shift in SHIFTS_MS:
            x = x_true.copy()
            x[torque] += shift * 1e-3
            chi.append(float(np.sum(by_channel(pa.evaluate(np.array(to_unconstrained(x, pa.lo, pa.hi)))[2], m)[..., 3:] ** 2)))
        print(f"{variant}: torque chi^2 {min(chi):.1f}; minus its minimum at delay shifts "
              + ", ".join(f"{s:+.1f} ms {c - min(chi):+.1f}" for s, c in zip(SHIFTS_MS, chi)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
