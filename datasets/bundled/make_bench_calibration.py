"""Make ``bench_calibration.json``: the bundled device's bench calibration and a population prior.

The bundled dataset's device (one machine, ``truth.json`` -> ``device``) had its parameters drawn
from the generator's spreads, so ``params.default_params()`` is *not* that machine: a fit of a
patient that holds the device at the defaults soaks the device's differences up into the patient's
parameters (the demo of session 1 fitted P3 at 76 N/m against a true 139 N/m). A lab measures its
device once on the bench; this script stands in for that measurement:

* every device parameter = the generator's true value + bench measurement error, one seeded draw
  from the stated uncertainty below (``BENCH``: relative or absolute standard deviation per
  group, with the bench method that would give it);
* every participant parameter = the population value of ``params.default_params()`` (a patient is
  not measured on the bench), and ``cohort`` holds the population spread of the tissue and shoulder
  parameters from the generator's spreads (``coexos_id/data/population.py``: ``SPREADS``,
  ``TISSUE_SCALE_SD``) — the Gaussian prior of the new-patient fit, standing in for a cohort fit.

The file is a complete parameter file (``paramfile.load`` reads it) in the format of a fit's
``params.json``, so ``coexos-id fit ... --prior datasets/bundled/bench_calibration.json`` runs the
new-patient workflow (``fit/README.md``) on it. Each device entry carries ``sd`` (the bench
uncertainty, SI). Regenerate from the repository root (seconds; the same seed gives the same file)::

    .venv/bin/python datasets/bundled/make_bench_calibration.py --overwrite
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SEED = 20261214

# (pattern on the flat name, kind, sd, bench method). "rel": sd relative to the value; "abs": SI.
BENCH = (
    (r"^sliders\.\w+\.stiffness_n_per_m$", "rel", 0.015, "force gauge on a displacement stage, 5 points"),
    (r"^sliders\.\w+\.preload_n$", "abs", 0.10, "force at zero displacement, same fit"),
    (r"^sliders\.\w+\.coulomb_n$", "rel", 0.05, "slow pull test, both directions"),
    (r"^sliders\.\w+\.stribeck_n$", "rel", 0.15, "break-away minus sliding force of the pull test"),
    (r"^sliders\.\w+\.viscous_n_s_per_m$", "rel", 0.10, "pull tests at three speeds"),
    (r"^drives\.\w+\.coulomb_nm$", "rel", 0.05, "constant-speed run-in of the unloaded joint, torque sensor"),
    (r"^drives\.\w+\.stribeck_nm$", "rel", 0.15, "break-away torque of the run-in"),
    (r"^drives\.\w+\.viscous_nm_s_per_rad$", "rel", 0.10, "run-in at three speeds"),
    (r"^drives\.\w+\.armature_kg_m2$", "rel", 0.0, "datasheet (motor and gear inertia), not measured"),
    (r"^drives\.R2\.balance_r2_nm$", "rel", 0.02, "static torque of the balance system at 90 deg"),
)


def bench_rule(name: str):
    for pat, kind, sd, how in BENCH:
        if re.match(pat, name):
            return kind, sd, how
    raise KeyError(f"no bench rule for device parameter {name!r}; add one to BENCH")


def population_sd(name: str, value: float) -> float | None:
    """Absolute spread of a participant parameter across the population (the generator's spreads)."""
    from coexos_id.data import population
    pr = population.spread_for(name, population.PARTICIPANT_SPREADS)
    if pr is None or pr.kind == "fixed":
        return None
    if pr.kind == "normal":
        return pr.sd
    sd_log = pr.sd
    if re.match(r"^tissue\.\w+\.hysteresis_", name):          # per-cuff common factor on top
        sd_log = math.hypot(pr.sd, population.TISSUE_SCALE_SD)
    return abs(value) * sd_log


def build(truth_path: Path, seed: int = SEED) -> dict:
    from coexos_id.model import params, units
    truth = json.loads(truth_path.read_text())
    true_dev = {n: e["value"] for n, e in truth["device"]["parameters"].items()}
    rng = np.random.Generator(np.random.PCG64(seed))
    defaults = params.default_params()
    flat = params.to_flat(defaults)
    doc_params, bench = {}, {}
    for n in flat:
        if n in true_dev:
            kind, sd, how = bench_rule(n)
            z = rng.standard_normal()
            v = true_dev[n] * (1.0 + sd * z) if kind == "rel" else true_dev[n] + sd * z
            sd_si = abs(true_dev[n]) * sd if kind == "rel" else sd
            flat[n] = v
            bench[n] = {"sd": sd_si, "method": how}
    p = params.from_flat(flat, defaults)     # checks bounds and units of every value
    for n, v in params.to_flat(p).items():
        e = {"value": float(v), "unit": units.unit_of(n)}
        if n in bench:
            e["sd"] = bench[n]["sd"]
            e["bench"] = bench[n]["method"]
        doc_params[n] = e
    population = {}
    for n, v in params.to_flat(defaults).items():
        if n.startswith(("tissue.", "shoulder.")):
            sd = population_sd(n, float(v))
            if sd:
                population[n] = {"mean": float(v), "std": float(sd), "unit": units.unit_of(n)}
    return {
        "format": params.FORMAT, "version": params.FORMAT_VERSION,
        "description": ("Bench calibration of the bundled dataset's device (simulated: the generator's true "
                        "values plus the bench measurement error stated per entry as sd) and the population "
                        "values of the participant parameters. 'cohort' is the population spread used as the "
                        "Gaussian prior of a new patient's fit. Made by datasets/bundled/make_bench_calibration.py "
                        f"(seed {seed}) from truth.json; see datasets/bundled/bench_calibration.md."),
        "source": "datasets/bundled/make_bench_calibration.py",
        "seed": seed,
        "parameters": doc_params,
        "cohort": population,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--truth", type=Path, default=HERE / "truth.json")
    ap.add_argument("--out", type=Path, default=HERE / "bench_calibration.json")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    from coexos_id import fileio
    from coexos_id.model import paramfile
    if a.out.exists() and not a.overwrite:
        print(f"{a.out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    doc = build(a.truth, a.seed)
    fileio.write_json_atomic(a.out, doc)
    paramfile.load(a.out)                    # the file must load as a parameter set
    print(f"wrote {a.out}: {sum('sd' in e for e in doc['parameters'].values())} bench-calibrated device "
          f"parameters, population prior on {len(doc['cohort'])} participant parameters")
    return 0


if __name__ == "__main__":
    sys.exit(main())
