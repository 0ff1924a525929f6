"""What one batched MJX step costs, part by part: variants of the step timed in one process.

Variants (each is the whole rollout of ``Simulator.rollout``, vmapped over parameter sets):
  * ``mjx.jac``          -- the cuff Jacobians by ``mjx.jac`` (a scan over the kinematic tree
                            per call), inner scan not unrolled: the step of session 1;
  * ``static mask``      -- the same Jacobians from a dof mask computed once in NumPy
                            (``Simulator._site_jacobian``; identical values);
  * ``static + unroll``  -- and the steps between two log samples unrolled into one loop
                            iteration (``Simulator(unroll=substeps - 1)``, the GPU default);
  * ``lean``             -- only the pipeline stages this model uses (kinematics, com, crb,
                            com_vel, passive, rne) and one Cholesky per step: the implicit-
                            damping one of ``mjx.euler`` (``mjx.forward`` factors M twice);
  * ``MJX core only``    -- the floor: ``fwd_position/velocity/actuation/acceleration + euler``
                            with none of our explicit forces (no springs, friction, tissue,
                            girdle, stops), unrolled.

Usage: python benchmarks/step_throughput/ablation.py [--batch 4096] [--seconds 1] [--x64]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp


def make_variants(sub: int) -> dict:
    """The variants, by name (imports inside: call after ``jaxsetup.configure``)."""
    from mujoco import mjx

    from coexos_id.physics import forces as physics
    from coexos_id.physics.sim import Simulator

    class JacSim(Simulator):
        def _site_jacobian(self, d, site):
            return mjx.jac(self.mx, d, d.site_xpos[site], int(self._site_body[site]))

    class CoreSim(Simulator):
        def step(self, mx, d, state, p, cond, q_ref, qd_ref, cfg):
            d = mjx.fwd_position(mx, d)
            d = mjx.fwd_velocity(mx, d)
            d = mjx.fwd_actuation(mx, d)
            d = mjx.fwd_acceleration(mx, d)
            d = d.replace(qacc=d.qacc_smooth)
            d = mjx.euler(mx, d)
            zero = jnp.zeros(5, d.qvel.dtype)
            return d, state, physics.StepForces(d.qfrc_applied, jnp.zeros_like(d.qvel), zero,
                                                jnp.zeros((2, 3), d.qvel.dtype))

    from mujoco.mjx._src import forward as mjx_forward
    from mujoco.mjx._src import passive as mjx_passive
    from mujoco.mjx._src import smooth

    from coexos_id.physics.forces import generalized_forces

    class LeanSim(Simulator):
        """Only the stages this model uses, and one factorisation per step (the implicit-damping one)."""
        def step(self, mx, d, state, p, cond, q_ref, qd_ref, cfg):
            d = smooth.kinematics(mx, d)
            d = smooth.com_pos(mx, d)
            d = smooth.crb(mx, d)
            forces, state = generalized_forces(self.snapshot(mx, d), state, p, cond, q_ref, qd_ref, cfg, self.layout)
            mt = mx.replace(dof_damping=mx.dof_damping + forces.extra_damping)
            d = smooth.com_vel(mt, d)
            d = mjx_passive.passive(mt, d)
            d = smooth.rne(mt, d)
            qfrc = d.qfrc_passive - d.qfrc_bias + forces.qfrc_applied
            m_h = d._impl.M + jnp.diag(mt.opt.timestep * mt.dof_damping)
            qacc = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(m_h), qfrc)
            d = mjx_forward._advance(mt, d.replace(qfrc_applied=forces.qfrc_applied, qacc=qacc), d.act_dot, qacc)
            return d, state, forces

    return {
        "mjx.jac": JacSim(substeps=sub, unroll=1),
        "static mask": Simulator(substeps=sub, unroll=1),
        "static + unroll": Simulator(substeps=sub, unroll=sub - 1),
        "lean + unroll": LeanSim(substeps=sub, unroll=sub - 1),
        "lean, no unroll": LeanSim(substeps=sub, unroll=1),
        "MJX core only": CoreSim(substeps=sub, unroll=sub - 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per rollout (1 ms steps)")
    ap.add_argument("--batch", type=int, nargs="+", default=[4096])
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variants", nargs="*", default=None, help="subset of the variant names")
    args = ap.parse_args()

    from coexos_id import jaxsetup
    jaxsetup.configure(x64=args.x64)
    from coexos_id.experiments import protocol
    from coexos_id.model import params
    from coexos_id.physics import forces as physics

    sub = 10
    variants = make_variants(sub)
    if args.variants:
        variants = {k: v for k, v in variants.items() if k in args.variants}
    sim0 = next(iter(variants.values()))
    p, cfg = params.default_params(), physics.default_sim_config()
    spec = protocol.experiment("III", speed_deg_s=60.0, settle_s=0.1)
    q, qd, _ = protocol.reference(spec, sim0.dt)
    n = int(args.seconds / sim0.dt) // sub * sub
    q, qd = q[:n], qd[:n]
    cond = spec.condition()
    dev = jax.devices()[0]
    print(f"machine: {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
          f"JAX {jax.__version__} on {dev.platform} ({dev.device_kind}); "
          f"{'float64' if args.x64 else 'float32'}; {n} steps per rollout (nv={sim0.mj.nv})", flush=True)

    print(f"{'variant':20s} {'batch':>6s} {'compile s':>10s} {'steps/s':>14s} {'vs mjx.jac':>11s} "
          f"{'max|dqpos| vs first':>20s}", flush=True)
    base, first = {}, {}
    for b in args.batch:
        batch_p = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), p)
        for name, sim in variants.items():
            fn = jax.jit(jax.vmap(sim.rollout, in_axes=(0, None, None, None, None)))
            t0 = time.perf_counter()
            qpos = jax.block_until_ready(fn(batch_p, cond, q, qd, cfg)).qpos
            compile_s = time.perf_counter() - t0
            dq = float(jnp.max(jnp.abs(qpos - first.setdefault(b, qpos))))
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                jax.block_until_ready(fn(batch_p, cond, q, qd, cfg))
                times.append(time.perf_counter() - t)
            rate = b * n / min(times)
            base.setdefault(b, rate if name == "mjx.jac" else None)
            ratio = rate / base[b] if base.get(b) else float("nan")
            print(f"{name:20s} {b:6d} {compile_s:10.1f} {rate:14,.0f} {ratio:11.2f} {dq:20.2e}", flush=True)


if __name__ == "__main__":
    main()
