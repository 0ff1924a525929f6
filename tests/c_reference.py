"""The tests' oracle for the native engine: C MuJoCo stepped by ``mj_step1``/``mj_step2`` with the forces
of the JAX force law (``physics.forces.generalized_forces``, jitted once, called with NumPy arrays) put
in between from Python -- the same step as ``sim.Simulator.step`` in C MuJoCo.

Was ``coexos_id/physics/reference.py`` (the simulated device's plant, 300-900 steps/s); the package now
runs the same physics as the C plugin (``physics/native``).  Here it separates the plugin's physics from
MJX's numerics: native and this oracle agree to ~1e-13 until the first slider breakaway (``test_native.py``);
native and MJX in ``test_parity.py``.
"""

from __future__ import annotations

import functools

import jax
import mujoco
import numpy as np

from coexos_id.model import build as model_lib
from coexos_id.model.params import Params
from coexos_id.physics.forces import (
    Condition,
    SimConfig,
    Snapshot,
    TissueState,
    generalized_forces,
    initial_tissue_state,
    sensor_torque_nm,
)
from coexos_id.physics.sim import Simulator, Trajectory


class ReferenceSimulator:
    """C MuJoCo driver of one trial; ``step`` is real-time capable for the simulated device."""

    def __init__(self, sim: Simulator, p: Params, cond: Condition, cfg: SimConfig):
        self.sim = sim
        self.m = model_lib.apply_numpy(sim.mj, p, sim.sex)
        self.d = mujoco.MjData(self.m)
        self.base_damping = self.m.dof_damping.copy()
        self.p, self.cond, self.cfg = p, cond, cfg
        self.state: TissueState = jax.tree.map(np.asarray, initial_tissue_state())
        self._forces = _jitted_forces(sim.layout)
        nv = self.m.nv
        self._jp = np.zeros((3, nv))
        self._jr = np.zeros((3, nv))
        self.last_forces = None

    def reset(self, q_ref0) -> None:
        mujoco.mj_resetData(self.m, self.d)
        self.d.qpos[:] = np.asarray(self.sim.initial_qpos(np.asarray(q_ref0, dtype=float)))
        self.state = jax.tree.map(np.asarray, initial_tissue_state())

    def compile_forces(self, q_ref, qd_ref) -> None:
        """Compile the jitted force function now (it takes seconds) rather than in the first
        :meth:`step`: the forces of the current state are computed and discarded, nothing changes."""
        mujoco.mj_fwdPosition(self.m, self.d)
        self._forces(self.snapshot(), self.state, self.p, self.cond, q_ref, qd_ref, self.cfg)

    def snapshot(self) -> Snapshot:
        m, d, idx = self.m, self.d, self.sim.idx
        def jac(site):
            mujoco.mj_jacSite(m, d, self._jp, self._jr, site)
            return self._jp.T.copy(), self._jr.T.copy()
        exo = [jac(a) for a, _ in idx.cuff_sites]
        arm = [jac(b) for _, b in idx.cuff_sites]
        e_ids = [a for a, _ in idx.cuff_sites]
        a_ids = [b for _, b in idx.cuff_sites]
        return Snapshot(qpos=d.qpos.copy(), qvel=d.qvel.copy(),
                        exo_pos=d.site_xpos[e_ids].copy(), exo_rot=d.site_xmat[e_ids].reshape(-1, 3, 3).copy(),
                        arm_pos=d.site_xpos[a_ids].copy(), arm_rot=d.site_xmat[a_ids].reshape(-1, 3, 3).copy(),
                        jacp_exo=np.stack([j[0] for j in exo]), jacr_exo=np.stack([j[1] for j in exo]),
                        jacp_arm=np.stack([j[0] for j in arm]), jacr_arm=np.stack([j[1] for j in arm]),
                        humerus_rot=d.xmat[idx.humerus_body].reshape(3, 3).copy())

    def step(self, q_ref, qd_ref, extra_torque=None):
        """One time step with the drives following ``q_ref``; ``extra_torque`` (5,) is added at R1-R5.

        Returns the StepForces of the step (NumPy).
        """
        m, d = self.m, self.d
        mujoco.mj_fwdPosition(m, d)
        forces, state = self._forces(self.snapshot(), self.state, self.p, self.cond,
                                     np.asarray(q_ref, float), np.asarray(qd_ref, float), self.cfg)
        forces = jax.tree.map(np.asarray, forces)
        self.state = jax.tree.map(np.asarray, state)
        m.dof_damping[:] = self.base_damping + forces.extra_damping
        mujoco.mj_step1(m, d)
        d.qfrc_applied[:] = forces.qfrc_applied
        if extra_torque is not None:
            d.qfrc_applied[list(self.sim.idx.active_dof)] += extra_torque
        mujoco.mj_step2(m, d)
        self.last_forces = forces
        return forces

    def warnings(self) -> dict[str, int]:
        return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(self.d.warning) if w.number}


@functools.lru_cache(maxsize=8)
def _jitted_forces(layout):
    return jax.jit(functools.partial(generalized_forces, lay=layout))


def rollout_c(sim: Simulator, p: Params, cond: Condition, q_ref, qd_ref, cfg: SimConfig) -> Trajectory:
    """C-MuJoCo counterpart of ``Simulator.rollout`` (same sampling, same outputs, NumPy)."""
    ref = ReferenceSimulator(sim, p, cond, cfg)
    q_ref, qd_ref = np.asarray(q_ref, float), np.asarray(qd_ref, float)
    n_log = q_ref.shape[0] // sim.substeps
    ref.reset(q_ref[0])
    rows = {k: [] for k in ("qpos", "qvel", "q_ref", "torque", "tissue")}
    dr = p.device.drives
    a = list(sim.idx.active_dof)  # noqa: E741
    for k in range(n_log):
        for s in range(sim.substeps):
            i = k * sim.substeps + s
            q0, v0 = ref.d.qpos.copy(), ref.d.qvel.copy()
            f = ref.step(q_ref[i], qd_ref[i])
            if s == 0:
                acc = (ref.d.qvel[a] - v0[a]) / sim.dt
                torque = np.asarray(sensor_torque_nm(f.drive_torque_nm, v0[a], acc, dr))
                for key, val in (("qpos", q0), ("qvel", v0), ("q_ref", q_ref[i]), ("torque", torque),
                                 ("tissue", f.tissue_force_n)):
                    rows[key].append(val)
    time = np.arange(n_log) * sim.log_dt
    st = {k: np.stack(v) for k, v in rows.items()}
    return Trajectory(time, st["qpos"], st["qvel"], st["q_ref"], st["torque"], st["tissue"])
