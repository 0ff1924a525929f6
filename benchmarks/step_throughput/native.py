"""Steps/s of the native engine against the Python C-MuJoCo reference and bare C MuJoCo (not a test).

    python benchmarks/step_throughput/native.py [--seconds 4] [--lanes 8] [--repeat 3]

Same trial (Experiment III, fast elevation) for every row; the best of ``--repeat`` runs.
Rows: ``reference.rollout_c`` (JAX forces called from Python each step), the native plugin on 1
thread and on all cores (``mujoco.rollout``, ``--lanes`` lanes), and the bare scene without the
plugin (MuJoCo's own physics only, no tissue: the arm is not carried) the same ways.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from coexos_id import jaxsetup


def _best(f, repeat):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--reference-seconds", type=float, default=1.0)
    ap.add_argument("--lanes", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    jaxsetup.configure(x64=True)
    from coexos_id.experiments import protocol
    from coexos_id.model import build as model_lib
    from coexos_id.model import params as params_lib
    from coexos_id.physics import forces
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
    import c_reference as reference    # the Python-driven C step: the tests' oracle
    from coexos_id.physics.native import engine as native
    from coexos_id.physics.sim import Simulator

    sim = Simulator("right", "male", substeps=10)
    p, cfg = params_lib.default_params(), forces.default_sim_config()
    spec = protocol.experiment("III", speed_deg_s=60.0, settle_s=0.1, hold_s=0.2)
    q, qd, _ = protocol.reference(spec, sim.dt)
    n = int(a.seconds / sim.dt)
    q, qd = np.resize(q, (n, 5)), np.resize(qd, (n, 5))   # repeat the trial if it is shorter
    cond = spec.condition()
    ncpu = os.cpu_count() or 1
    rows = []

    nr = int(a.reference_seconds / sim.dt) // sim.substeps * sim.substeps
    reference.rollout_c(sim, p, cond, q[:sim.substeps], qd[:sim.substeps], cfg)    # compile the forces
    t = _best(lambda: reference.rollout_c(sim, p, cond, q[:nr], qd[:nr], cfg), 1)
    rows.append(("reference.rollout_c (Python forces)", 1, nr / t))

    m = native.native_model_for(sim)
    native.write_native_params(m, p, cond, cfg, sim.sex)
    z0 = native.initial_state(m, np.asarray(sim.initial_qpos(q[0])))
    u = native.controls(q, qd)[None]
    d1 = [mujoco.MjData(m)]
    t = _best(lambda: mj_rollout.rollout(m, d1, z0[None], u), a.repeat)
    rows.append(("native plugin, mujoco.rollout", 1, n / t))
    dn = [mujoco.MjData(m) for _ in range(ncpu)]
    zs, us = np.repeat(z0[None], a.lanes, 0), np.repeat(u, a.lanes, 0)
    t = _best(lambda: mj_rollout.rollout(m, dn, zs, us), a.repeat)
    rows.append((f"native plugin, mujoco.rollout x{a.lanes} lanes", ncpu, a.lanes * n / t))

    bare = model_lib.apply_numpy(sim.mj, p, sim.sex)
    bd = mujoco.MjData(bare)
    bd.qpos[:] = np.asarray(sim.initial_qpos(q[0]))
    bz = np.empty(mujoco.mj_stateSize(bare, native.STATE_SPEC))
    mujoco.mj_getState(bare, bd, bz, native.STATE_SPEC)
    t = _best(lambda: mj_rollout.rollout(bare, [bd], bz[None], nstep=n), a.repeat)
    rows.append(("bare C MuJoCo (no plugin), mujoco.rollout", 1, n / t))
    bdn = [mujoco.MjData(bare) for _ in range(ncpu)]
    t = _best(lambda: mj_rollout.rollout(bare, bdn, np.repeat(bz[None], a.lanes, 0), nstep=n), a.repeat)
    rows.append((f"bare C MuJoCo (no plugin), mujoco.rollout x{a.lanes} lanes", ncpu, a.lanes * n / t))

    print(f"machine: {platform.machine()} {ncpu} cores, {platform.platform()}; mujoco {mujoco.__version__}; "
          f"trial: Experiment III, {a.seconds:g} s at {sim.dt * 1e3:g} ms steps")
    print(f"{'path':58s} {'threads':>7s} {'steps/s':>12s}")
    for name, th, sps in rows:
        print(f"{name:58s} {th:7d} {sps:12,.0f}")
    print(f"native / bare (1 thread): {rows[1][2] / rows[3][2]:.2f}; native / reference: {rows[1][2] / rows[0][2]:,.0f}x")


if __name__ == "__main__":
    main()
