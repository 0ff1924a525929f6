# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 — A parameter sweep with sensitivity plots
#
# A sweep is a TOML file (`fit/sweeps/*.toml`): parameters with ranges or lists, a design (grid,
# Latin hypercube, Sobol), the experiments and the metrics. `coexos_id.sweep.run` simulates every
# sample on the engine `[run] backend` names -- `native` (the C plugin, every (sample, experiment) a
# lane of `mujoco.rollout` on all cores; nothing compiles) or `mjx` (one jit + vmap program per chunk,
# sharded over every local device); `auto`, the default, is native on a CPU -- writes one Parquet
# table of parameters and metrics, and can resume after a kill; `coexos_id.sweep.plots`
# (what `coexos-id plot-sweep` calls) draws the sensitivities: Spearman rank correlations,
# metric-against-parameter scatter plots and pairwise heat maps.
#
# * `COEXOS_NOTEBOOK_SIZE=full` (the default) runs the design question of `fit/sweeps/p3_spring.toml`
#   — which P3 spring? — with 64 Sobol samples instead of the file's 4,096 (seconds with the native
#   engine on two CPU cores, or with MJX on a GPU);
# * `small` (the tests) runs a tiny sweep: 6 Latin-hypercube samples of the upper-arm mass and the
#   P3 stiffness, over very short versions of Experiments I and III: the sweep tests' file.
#
# Outputs in `$COEXOS_NOTEBOOK_OUT` (default `out/notebooks/03_parameter_sweep/`): the sweep folder
# (`results.parquet`, `manifest.json`), `plots/` and `sensitivity.json` (the tests check its signs).

# %%
import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from coexos_id import jaxsetup

jaxsetup.configure(x64=True)
from coexos_id.sweep import config, design, files, plots  # noqa: E402
from coexos_id.sweep import run as sweep  # noqa: E402

ROOT = Path(os.environ.get("COEXOS_ROOT", Path.cwd()))
while not (ROOT / "fit" / "sweeps").is_dir() and ROOT != ROOT.parent:
    ROOT = ROOT.parent
SIZE = os.environ.get("COEXOS_NOTEBOOK_SIZE", "full")
OUT = Path(os.environ.get("COEXOS_NOTEBOOK_OUT", ROOT / "out" / "notebooks" / "03_parameter_sweep"))
OUT.mkdir(parents=True, exist_ok=True)
print(f"size {SIZE}; outputs in {OUT}")

# %% [markdown]
# ## The sweep file
#
# Every key is checked when the file is read (an unknown key, a range without a unit, a window that
# the experiment does not reach: an error naming the file and the key).

# %%
# The small sweep: fit/sweeps/tiny.toml (two 0.34 s trials: settle, ramp to 5 deg, hold,
# 5 -> 15 -> 5 deg at 90 deg/s), the file tests/test_sweep.py runs too.
SMALL = (ROOT / "fit" / "sweeps" / "tiny.toml").read_text()
if SIZE == "small":
    path = OUT / "tiny.toml"
    path.write_text(SMALL)
    cfg = config.load_config(path)
else:
    path = ROOT / "fit" / "sweeps" / "p3_spring.toml"
    cfg = config.load_config(path)
    # run.x64 = false in the file: this notebook runs in float64, so say so, and cut the design.
    cfg = dataclasses.replace(cfg, n_samples=64, run=dataclasses.replace(cfg.run, x64=True))
print(path.read_text() if SIZE == "small" else f"{path} (n_samples 64, float64)")
print(f"{design.n_total(cfg)} samples x {len(cfg.experiments)} experiment(s): {', '.join(cfg.labels)}")
print("parameters:", ", ".join(f"{a.name}" for a in cfg.parameters))

# %% [markdown]
# ## Run it
#
# `mode="overwrite"` replaces a previous run of this notebook; `coexos-id sweep FILE --out DIR
# --resume` continues a killed one (finished chunks are kept, each checked against the config's
# digest).

# %%
res = sweep.run_sweep(cfg, OUT / "sweep", mode="overwrite", progress=False)
table, meta = files.read_results(OUT / "sweep")
cols = plots.table_columns(table)
engine = meta["backend"]
print(f"{res.plan.n_samples} samples in {res.plan.n_chunks} chunk(s) of {res.plan.chunk_size} on the {engine} "
      f"engine: {res.samples_per_s:.2f} samples/s{' after compiling' if engine == 'mjx' else ''}")
print("columns:", ", ".join(table.column_names[:12]), "...")

# %% [markdown]
# ## Sensitivity
#
# `plot_all` writes `sensitivity.csv` (Spearman's rho of every metric against every parameter),
# `sensitivity.png` (the same as a heat map), `scatter.png` and a pairwise heat map per metric.

# %%
metrics = plots.default_metrics(cols, meta["experiments"])
for lab in cfg.labels:                      # also the R2 torque peak, a sign everybody can predict
    c = f"{lab}.torque_R2_peak_nm"
    if c in cols and c not in metrics and np.nanstd(cols[c]) > 0:
        metrics.append(c)
written = plots.plot_all(table, meta, OUT / "plots", metrics=metrics, overwrite=True)
for f in written:
    print("wrote", f)
rho = plots.spearman_matrix(cols, list(cfg.names), metrics)
sens = {m: {p: float(rho[i, j]) for j, p in enumerate(cfg.names)} for i, m in enumerate(metrics)}
for m, row in sens.items():
    print(f"{m:40s} " + "  ".join(f"{p.split('.')[-2]}.{p.split('.')[-1]}: {v:+.2f}" for p, v in row.items()))

# %% [markdown]
# What to read from it (small sweep): a heavier upper arm loads the upper-arm strap more and R2
# lifts more, so `I.force_upper_arm_peak_n` and `I.torque_R2_peak_nm` rise with
# `arm.upper_arm_mass_kg` (rho close to +1). Experiment I straps only the upper arm, so the
# forearm cuff carries nothing there. In the full sweep, read how the P3 spring's stiffness and
# preload move `I.d3_max_m` (the paper measures 95 mm), the loop area (the lag on the way down) and
# the upper-arm cuff's peak force, against the tissue's stiffness as a nuisance: the design question
# of `fit/sweeps/p3_spring.toml`.

# %%
from IPython.display import Image, display  # noqa: E402

display(Image(filename=str(OUT / "plots" / "sensitivity.png")))
summary = {"size": SIZE, "samples": int(res.plan.n_samples), "parameters": list(cfg.names),
           "sensitivity": sens,
           "diverged": {lab: int(np.sum(cols[f"{lab}.diverged"])) for lab in cfg.labels},
           "forearm_force_peak_n": {lab: float(np.max(cols[f"{lab}.force_forearm_peak_n"])) for lab in cfg.labels},
           "plots": [str(f) for f in written]}
(OUT / "sensitivity.json").write_text(json.dumps(summary, indent=1))
print(f"wrote {OUT / 'sensitivity.json'}")
