"""The compiled chunk program of a sweep (``run.backend = "mjx"``): jit(shard_map(vmap over samples(vmap
over experiments))).  The native backend's counterpart is :mod:`coexos_id.sweep.native`.

**Execution.**  A chunk is a fixed number of samples; its leading axis is
sharded over a 1-D ``Mesh`` of the devices (``jax.sharding``, axis
``"sample"``) with ``jax.shard_map``, so every device runs the same vmapped
rollout on its slice with no communication.  The last chunk is padded (with
copies of its last sample) to the same shape, so one compiled program serves
every chunk.  The program is compiled once per process and its memory checked
against the plan before anything runs.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from coexos_id.sweep.config import SweepConfigError
from coexos_id.sweep.plan import Plan, SweepInputs, gib


@functools.lru_cache(maxsize=16)
def _program(sim, names: tuple[str, ...], lay, keep_traj: bool, every: int, device_ids: tuple[int, ...]):
    """jit(shard_map(vmap over samples(vmap over experiments(rollout -> metrics)))) on a 1-D mesh."""
    import jax
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    from coexos_id.model import params
    from coexos_id.sweep.metrics import trajectory_record, trial_metrics

    by_id = {d.id: d for d in jax.devices()}
    mesh = Mesh(np.array([by_id[i] for i in device_ids]), ("sample",))
    # The base parameters travel as one flat vector, a runtime input (one program
    # serves every base file); every scalar of a fixed template is replaced by it.
    template = params.default_params()
    all_names = params.flat_names(template)
    swept = np.array([all_names.index(n) for n in names])

    def one(values, base, cond, q, qd, phase, valid, window, simcfg):
        p = params.with_values(template, all_names, base.at[swept].set(values))
        traj = sim.rollout(p, cond, q, qd, simcfg)
        m = trial_metrics(traj, phase, valid, window, lay)
        return (m, trajectory_record(traj, lay, every)) if keep_traj else (m,)

    per_exp = jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0, 0, None, None))
    per_sample = jax.vmap(per_exp, in_axes=(0,) + (None,) * 8)
    # No collectives inside: each device runs the vmapped program on its slice.  The
    # varying-axis check is off because MJX's scans start from replicated carries.
    f = jax.shard_map(per_sample, mesh=mesh, in_specs=(P("sample"),) + (P(),) * 8, out_specs=P("sample"),
                      check_vma=False)
    return jax.jit(f), mesh


def _global(x, sharding):
    """A (possibly multi-host) global array from a host array every process holds whole."""
    import jax
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def to_host(tree):
    """Device results -> NumPy on the host (gathered from every process when there are several)."""
    import jax
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree.map(np.asarray, jax.device_get(tree))


@dataclasses.dataclass
class Executor:
    """A compiled chunk program and the replicated inputs, on a mesh of devices."""
    inputs: SweepInputs
    plan: Plan
    compiled: object
    consts: tuple
    values_sharding: object
    dtype: object
    compiled_bytes: int | None
    pads = True                   # every chunk has the compiled shape: the last one is padded to it

    def dispatch(self, values: np.ndarray):
        """Start one chunk (values (padded_chunk, P)); returns device arrays (asynchronous)."""
        return self.compiled(_global(values.astype(self.dtype), self.values_sharding), *self.consts)

    @staticmethod
    def fetch(result):
        """A dispatched chunk's results on the host (NumPy)."""
        return to_host(result)

    def devices_text(self) -> list[str]:
        return [str(d) for d in self.values_sharding.mesh.devices.flat]


_COMPILED: dict = {}


def make_executor(inputs: SweepInputs, pl: Plan, devices, chunk_key: str = "run.chunk_size") -> Executor:
    """Compile the chunk program once (cached per process) and check its memory before anything runs."""
    import jax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from coexos_id.sweep.metrics import MetricLayout
    cfg = inputs.cfg
    lay = MetricLayout.of(inputs.sim, cfg.metrics)
    ids = tuple(d.id for d in devices)
    fn, mesh = _program(inputs.sim, cfg.names, lay, cfg.trajectories, cfg.trajectory_every, ids)
    rep, shard = NamedSharding(mesh, P()), NamedSharding(mesh, P("sample"))
    dtype = jax.dtypes.canonicalize_dtype(np.float64)          # float64 under x64, else float32
    as_f = lambda x: np.asarray(x, dtype=dtype)
    from coexos_id.model import params
    base_flat = np.array(list(params.to_flat(inputs.base).values()))
    consts = (_global(as_f(base_flat), rep),
              jax.tree.map(lambda x: _global(as_f(x), rep), inputs.conds),
              _global(as_f(inputs.q_ref), rep), _global(as_f(inputs.qd_ref), rep),
              _global(inputs.phase, rep), _global(inputs.valid, rep),
              _global(np.asarray(cfg.window_phases, np.int32), rep),
              jax.tree.map(lambda x: _global(as_f(x), rep), inputs.sim_config))
    values_shape = jax.ShapeDtypeStruct((pl.padded_chunk, len(cfg.names)), dtype, sharding=shard)
    key = (inputs.sim, cfg.names, lay, cfg.trajectories, cfg.trajectory_every, ids, pl.padded_chunk,
           inputs.q_ref.shape, str(dtype))
    if key not in _COMPILED:
        compiled = fn.lower(values_shape, *consts).compile()
        need = None
        try:
            ma = compiled.memory_analysis()
            if ma is not None:
                need = int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
        except Exception:      # not every backend reports it
            need = None
        _COMPILED[key] = (compiled, need)
    compiled, need = _COMPILED[key]
    if need is not None and need > pl.usable_bytes_per_device:
        fits = int(pl.per_device * pl.usable_bytes_per_device / need) * pl.n_devices
        raise ProgramTooLarge(
            f"{cfg.source}: {chunk_key} = {pl.chunk_size}: the compiled program needs {gib(need)} per device, "
            f"more than the {gib(pl.usable_bytes_per_device)} usable; use a chunk of at most {max(fits, 1)}", fits)
    return Executor(inputs, pl, compiled, consts, shard, dtype, need)


class ProgramTooLarge(SweepConfigError):
    """The compiled chunk program needs more memory than the device has; ``fits`` is a chunk size that would."""

    def __init__(self, msg: str, fits: int):
        super().__init__(msg)
        self.fits = fits
