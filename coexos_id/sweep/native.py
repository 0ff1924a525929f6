"""The native chunk executor of a sweep: every (sample, experiment) pair one lane of ``mujoco.rollout``.

The counterpart of :mod:`coexos_id.sweep.execute` for ``run.backend = "native"``: a chunk's
samples are crossed with the experiments into lanes, each lane's parameters are written into a
pooled copy of the native model (:func:`coexos_id.physics.backend.rollout_lanes`: nothing compiles,
all cores through ``mujoco.rollout``'s threads) and the metrics are the functions of
:mod:`coexos_id.sweep.metrics`, computed in NumPy on each lane's trajectory.

**Horizons.**  Each experiment runs for its own horizon only; its logged trajectory is then padded
to the sweep's common length by repeating its last sample.  The padding lies outside ``valid``, so
the metrics ignore it as they ignore the MJX program's (which simulates the held last pose on);
stored trajectories beyond an experiment's horizon therefore hold its last sample.

**Pipelining.**  A chunk runs on one worker thread (``mujoco.rollout`` releases the GIL), so the
host writes the previous chunk's files while the next one computes, as with the MJX program.
Only one chunk computes at a time: its lanes own the pooled models until it is done.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses

import numpy as np

from coexos_id.sweep.plan import Plan, SweepInputs


def pad_rows(x: np.ndarray, n: int) -> np.ndarray:
    """``x`` (T, ...) grown to ``n`` rows by repeating its last row."""
    return np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], axis=0)]) if n > x.shape[0] else x[:n]


def experiment_conditions(inputs: SweepInputs) -> list:
    """The stacked ``inputs.conds`` (leading axis E) as one NumPy ``Condition`` per experiment."""
    import jax
    return [jax.tree.map(lambda x, e=e: np.asarray(x)[e], inputs.conds) for e in range(len(inputs.n_steps))]


def param_setter(base, names: tuple[str, ...]):
    """``values -> params.with_values(base, names, values, xp=numpy)``, about 20x cheaper per call.

    ``with_values`` maps every flat name to its field on each call; here the swept scalars' places
    among the NumPy leaves of ``base`` are found once (by setting marker values), and each call copies
    only the leaves it changes.
    """
    import jax

    from coexos_id.model import params
    leaves, tree = jax.tree.flatten(jax.tree.map(np.asarray, base))
    markers = -1.2345e200 * (1.0 + np.arange(len(names)))
    marked = jax.tree.leaves(params.with_values(base, names, markers, xp=np))
    places = []
    for mk in markers:
        hits = [(i, tuple(ix)) for i, leaf in enumerate(marked) for ix in np.argwhere(np.asarray(leaf) == mk)]
        if len(hits) != 1:         # a base value equal to a marker: no shortcut
            return lambda v: params.with_values(base, names, v, xp=np)
        places.append(hits[0])
    touched = sorted({i for i, _ in places})

    def setter(values):
        new = list(leaves)
        for i in touched:
            new[i] = leaves[i].astype(np.float64, copy=True)
        for (i, ix), v in zip(places, values):
            new[i][ix] = v
        return jax.tree.unflatten(tree, new)
    return setter


def run_chunk(inputs: SweepInputs, values: np.ndarray, conds: list, nthread: int | None = None, setter=None):
    """Metrics (n, E, M) and, with ``output.trajectories``, the stored trajectories of ``values`` (n, P).

    ``conds``: :func:`experiment_conditions`; ``setter``: :func:`param_setter` of the base parameters and
    the swept names (default: made here).
    """
    from coexos_id.physics import backend
    from coexos_id.physics.sim import Trajectory
    from coexos_id.sweep.metrics import MetricLayout, trajectory_record, trial_metrics
    cfg, sim = inputs.cfg, inputs.sim
    n, n_exp = values.shape[0], len(inputs.n_steps)
    setter = param_setter(inputs.base, cfg.names) if setter is None else setter
    ps = [setter(v) for v in values]
    lanes = [(i, e) for i in range(n) for e in range(n_exp)]
    trajs = backend.rollout_lanes(sim, [ps[i] for i, _ in lanes], [conds[e] for _, e in lanes],
                                  [inputs.q_ref[e, :inputs.n_steps[e]] for _, e in lanes],
                                  [inputs.qd_ref[e, :inputs.n_steps[e]] for _, e in lanes],
                                  inputs.sim_config, nthread=nthread)
    lay = MetricLayout.of(sim, cfg.metrics)
    window = np.asarray(cfg.window_phases, np.int32)
    t_log = inputs.phase.shape[1]
    metrics, records = [], []
    for (i, e), tr in zip(lanes, trajs):
        padded = Trajectory(*(pad_rows(np.asarray(x), t_log) for x in
                              (tr.time_s, tr.qpos, tr.qvel, tr.q_ref, tr.torque_sensor_nm, tr.tissue_force_n)))
        metrics.append(trial_metrics(padded, inputs.phase[e], inputs.valid[e], window, lay))
        if cfg.trajectories:
            records.append(trajectory_record(padded, lay, cfg.trajectory_every))
    m = np.stack(metrics).reshape(n, n_exp, -1)
    if not cfg.trajectories:
        return (m,)
    return m, {k: np.stack([r[k] for r in records]).reshape((n, n_exp) + records[0][k].shape)
               for k in records[0]}


@dataclasses.dataclass
class NativeExecutor:
    """Runs chunks of samples on the native engine; the interface of :class:`.execute.Executor`."""
    inputs: SweepInputs
    plan: Plan
    threads: int
    conds: list                         # experiment_conditions(inputs)
    setter: object                      # param_setter(inputs.base, names)
    compiled_bytes: int | None = None   # nothing is compiled
    pads: bool = False                  # a short last chunk runs as it is

    def dispatch(self, values: np.ndarray) -> concurrent.futures.Future:
        """Start one chunk (values (n, P)) on the worker thread."""
        return _worker().submit(run_chunk, self.inputs, np.asarray(values, np.float64), self.conds, self.threads,
                                self.setter)

    @staticmethod
    def fetch(result: concurrent.futures.Future):
        """The chunk's results as NumPy: ``(metrics,)`` or ``(metrics, trajectories)``."""
        return result.result()

    def devices_text(self) -> list[str]:
        return [f"native engine: mujoco.rollout on {self.threads} thread(s)"]


_WORKER: list[concurrent.futures.ThreadPoolExecutor] = []


def _worker() -> concurrent.futures.ThreadPoolExecutor:
    """The process's one chunk thread: chunks of every sweep run one after another (they share the pool
    of native models)."""
    if not _WORKER:
        _WORKER.append(concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="sweep-native"))
    return _WORKER[0]


def make_native_executor(inputs: SweepInputs, pl: Plan) -> NativeExecutor:
    from coexos_id.physics import backend
    threads = backend.default_threads(pl.chunk_size * len(inputs.n_steps))
    return NativeExecutor(inputs, pl, threads, experiment_conditions(inputs),
                          param_setter(inputs.base, inputs.cfg.names))
