"""Steps/s of one rollout and of a batch: MJX (this package) against C MuJoCo, in one process.

Peers, all on the same machine in the same run:
  * C MuJoCo, bare MJCF: ``mujoco.rollout`` on all cores with zero applied force.
    An upper bound for C: it runs none of our physics (springs, smooth friction,
    tissue hysteresis, girdle), which ``mujoco.rollout`` cannot express.
  * C MuJoCo with our physics: ``tests/c_reference.py`` (mj_step1/mj_step2 with the
    jitted force function called from Python each step) -- what the parity test runs.
  * MJX: ``Simulator.rollout`` jitted (batch 1) and vmapped (batch B), float32.

Usage: python benchmarks/step_throughput/run.py [--seconds 2] [--batch 64] [--x64]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per rollout")
    ap.add_argument("--batch", type=int, nargs="+", default=[64])
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    from coexos_id import jaxsetup
    jaxsetup.configure(x64=args.x64)
    import mujoco
    from mujoco import rollout as c_rollout

    from coexos_id.experiments import protocol
    from coexos_id.model import params
    from coexos_id.physics import forces as physics
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
    import c_reference as reference    # the Python-driven C step: the tests' oracle
    from coexos_id.physics.sim import Simulator

    sim = Simulator(substeps=10)
    p, cfg = params.default_params(), physics.default_sim_config()
    spec = protocol.experiment("III", speed_deg_s=60.0, settle_s=0.1)
    q, qd, _ = protocol.reference(spec, sim.dt)
    n = int(args.seconds / sim.dt) // sim.substeps * sim.substeps
    q, qd = q[:n], qd[:n]
    cond = spec.condition()
    dev = jax.devices()[0]
    print(f"machine: {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
          f"JAX {jax.__version__} on {dev.platform} ({dev.device_kind}); mujoco {mujoco.__version__}; "
          f"{'float64' if args.x64 else 'float32'}; {n} steps per rollout (nq={sim.mj.nq}, nv={sim.mj.nv})")

    def best(fn):
        fn()   # warm-up (compile)
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return min(times)

    rows = []
    # C, bare MJCF, mujoco.rollout (nthread = all cores)
    m = sim.mj
    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    d0 = mujoco.MjData(m)
    state0 = np.zeros(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(m, d0, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    for b in [1] + args.batch:
        init = np.tile(state0, (b, 1))
        t = best(lambda: c_rollout.rollout(m, datas, init, nstep=n))
        rows.append((f"C mujoco.rollout, bare MJCF, {nthread} threads", b, b * n / t))
    # C with our physics (Python-driven, one trial)
    t = best(lambda: reference.rollout_c(sim, p, cond, q, qd, cfg))
    rows.append(("C MuJoCo + coexos physics (Python loop)", 1, n / t))
    # MJX
    one = jax.jit(sim.rollout)
    t = best(lambda: jax.block_until_ready(one(p, cond, q, qd, cfg)))
    rows.append(("MJX rollout (jit)", 1, n / t))
    for b in args.batch:
        batch_p = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), p)
        many = jax.jit(jax.vmap(sim.rollout, in_axes=(0, None, None, None, None)))
        t = best(lambda: jax.block_until_ready(many(batch_p, cond, q, qd, cfg)))
        rows.append(("MJX rollout (jit + vmap over parameter sets)", b, b * n / t))

    c_bare = {b: r for name, b, r in rows if name.startswith("C mujoco.rollout")}
    print(f"{'runner':58s} {'batch':>6s} {'steps/s':>12s} {'vs C bare':>10s}")
    for name, b, rate in rows:
        ratio = rate / c_bare[b] if b in c_bare else float("nan")
        print(f"{name:58s} {b:6d} {rate:12,.0f} {ratio:10.3f}")


if __name__ == "__main__":
    main()
