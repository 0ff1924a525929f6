"""Sweep throughput: the sharded sweep program (MJX) against ``mujoco.rollout`` (C), in one process.

What runs, all on the same machine in the same run:

* **MJX sweep program** -- exactly what ``coexos-id sweep`` compiles with ``run.backend = "mjx"``: parameters set by
  ``params.with_values`` inside ``vmap``, the rollout with all of our physics (springs,
  smooth friction, tissue hysteresis, girdle, end stops), the metrics, ``shard_map`` over
  a 1-D mesh of ``jax.devices()``.  One batch = one compiled call (no file I/O).
* **C MuJoCo, bare MJCF** -- ``mujoco.rollout`` on all CPU cores from the same initial
  state, zero control.  It runs *none* of our explicit physics (``mujoco.rollout`` cannot
  call Python forces), so it is an upper bound for C, not a like-for-like peer.
* **Native sweep** -- the project's own native sweep path (``run.backend = "native"``,
  ``coexos_id/sweep/native.py``): per chunk of the sweep's own size, each sample's parameters
  written into a pooled native model (no recompilation; the time to write them is printed apart),
  ``mujoco.rollout`` of the C plugin's full coexos physics on all cores with Experiment III's
  reference as the controls, the trajectories sampled and the metrics computed: the like-for-like
  C peer of the MJX program (``--skip-native`` to leave it out).

Also printed: memory per batch size (the compiled program's own figure per device, from
``memory_analysis``, and the process peak: ``memory_stats()["peak_bytes_in_use"]`` on a
GPU, the peak RSS on a CPU; both peaks only grow, so batches run in increasing order),
and -- for issue 8 -- the scaling over the number of devices: steps/s on 1..N devices
(weak scaling by default: the same batch per device), the efficiency against one device,
and whether the sharded results equal the one-device results.

Usage::

    python benchmarks/sweep_throughput/run.py                        # 1 256 4096 16384 samples, 1 s trials
    python benchmarks/sweep_throughput/run.py --batches 1 16 64 --seconds 0.2 --scaling-batch 16
    python benchmarks/sweep_throughput/run.py --host-devices 4 ...   # CPU: split the host into 4 devices
    python benchmarks/sweep_throughput/run.py --skip-c --devices 1 2 4 8 --scaling-batch 4096   # issue 8
    python benchmarks/sweep_throughput/run.py --skip-mjx --batches 4096 16384 --devices      # the C peer only

Needs only the project's dependencies (JAX with CUDA on a GPU machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

CONFIG = """
[sweep]
name = "throughput"
design = "lhs"
n_samples = {n}
seed = 0
substeps = {substeps}

[parameters]
"sliders.P3.stiffness_n_per_m" = {{ range = [50.0, 600.0], unit = "N/m" }}
"tissue.upper_arm.elastic_n_per_m" = {{ range = [100.0, 1500.0], unit = "N/m" }}
"tissue.forearm.radial_stiffness_n_per_m" = {{ range = [1500.0, 4500.0], unit = "N/m" }}
"arm.upper_arm_mass_kg" = {{ range = [1.5, 3.0], unit = "kg" }}

[[experiments]]
name = "III"
seconds = {seconds}

[metrics]
window_phases = "all"

[run]
backend = "{backend}"
x64 = {x64}
chunk_size = {chunk}
memory_fraction = 0.9
"""


def print_batches(rows, c_rate, steps_per_sample) -> None:
    print(f"\n{steps_per_sample} simulation steps (1 ms) per sample; MJX and the native engine run the full "
          f"coexos physics, C runs the bare MJCF")
    print(f"{'runner':48s} {'batch':>6s} {'steps/s':>13s} {'vs C':>7s} {'compile s':>9s} "
          f"{'program MiB/dev':>15s} {'estimate MiB/dev':>16s} {'peak MiB':>9s}")
    for r in rows:
        ratio = r.get("vs_c") or (r["steps_s"] / c_rate[r["batch"]]
                                  if r["batch"] in c_rate and not r["runner"].startswith("C ") else None)
        extra = (f"{r['compile_s']:9.1f} {r['program_mib']:15.1f} {r['estimate_mib']:16.1f} {r['peak_mib']:9.0f}"
                 if "compile_s" in r else "")
        ratio_s = f"{ratio:7.2f}" if ratio else ""
        print(f"{r['runner']:48s} {r['batch']:6d} {r['steps_s']:13,.0f} {ratio_s:>7s} {extra}")
    if any("peak_kind" in r for r in rows):
        print(f"(peak MiB: {next(r['peak_kind'] for r in rows if 'peak_kind' in r)}, cumulative over the run)")


def best_of(fn, repeats: int) -> float:
    """Wall time of ``fn()``: one untimed warm-up call, then the best of ``repeats`` timed calls [s]."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def best_of_pair(fa, fb, repeats: int) -> tuple[float, float]:
    """Best wall times of ``fa()`` and ``fb()`` called alternately (one untimed warm-up each) [s]."""
    fa(), fb()
    best_a = best_b = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fa()
        best_a = min(best_a, time.perf_counter() - t)
        t = time.perf_counter()
        fb()
        best_b = min(best_b, time.perf_counter() - t)
    return best_a, best_b


def native_rows(args, n_steps: int, config, c_runs: dict) -> list[dict]:
    """The project's native sweep path (``run.backend = "native"``, :mod:`coexos_id.sweep.native`): per chunk,
    the parameters written into pooled native models, ``mujoco.rollout`` of the lanes on all threads, the
    trajectories sampled and the metrics computed in NumPy -- what ``coexos-id sweep`` runs, without the files.

    Each native call alternates with the bare C run of the same batch (``c_runs[b]``), and ``vs C`` is
    the ratio of the two best times: on a shared machine both then see the same load."""
    import numpy as np

    from coexos_id.model import params
    from coexos_id.physics import backend
    from coexos_id.physics.native import engine
    from coexos_id.sweep import design, native, plan

    rows = []
    for b in sorted(args.batches):
        cfg = config(b, backend="native", chunk=args.native_chunk)
        inputs = plan.build_inputs(cfg)
        assert inputs.steps_per_sample == n_steps, (inputs.steps_per_sample, n_steps)
        pl = plan.plan_chunks(inputs, b, devices=())          # native: the host's threads, no JAX devices
        ex = native.make_native_executor(inputs, pl)
        values = design.design(cfg)
        chunks = [values[pl.chunk_rows(k).start:pl.chunk_rows(k).stop] for k in range(pl.n_chunks)]

        def run_sweep_chunks():
            pending = None
            for v in chunks:                     # as sweep.run._run_chunks: dispatch the next, then fetch
                result = ex.dispatch(v)
                if pending is not None:
                    ex.fetch(pending)
                pending = result
            ex.fetch(pending)
        best, best_c = best_of_pair(run_sweep_chunks, c_runs[b], args.repeats)
        rate, c_rate = b * n_steps / best, b * n_steps / best_c
        # the parameter writing alone, per sample (NumPy since write_native_params stopped using JAX)
        sim, m = inputs.sim, backend.pool_for(inputs.sim).take(1)[0]
        k = min(b, 256)
        t = time.perf_counter()
        for v in values[:k]:
            engine.write_native_params(m, params.with_values(inputs.base, cfg.names, v, xp=np),
                                       ex.conds[0], inputs.sim_config, sim.sex)
        write_ms = 1e3 * (time.perf_counter() - t) / k
        rows.append(dict(runner=f"native sweep (full physics, metrics), {ex.threads} threads", batch=b,
                         steps_s=rate, vs_c=rate / c_rate, c_interleaved_steps_s=c_rate, chunk=pl.chunk_size,
                         write_params_ms=write_ms))
        print(f"  native batch {b}: {rate:,.0f} steps/s ({rate / c_rate:.2f} of bare C at {c_rate:,.0f} steps/s, "
              f"interleaved); chunks of {pl.chunk_size} samples, {ex.threads} threads; parameters written in "
              f"{write_ms:.3f} ms per sample", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 256, 4096, 16384], help="samples per call")
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per sample (1 ms steps)")
    ap.add_argument("--substeps", type=int, default=10)
    ap.add_argument("--x64", action="store_true", help="float64 (default float32, as sweeps run)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per batch (the best is reported)")
    ap.add_argument("--skip-c", action="store_true", help="skip the mujoco.rollout peer")
    ap.add_argument("--skip-mjx", action="store_true", help="skip the MJX batches (run only the C peer)")
    ap.add_argument("--skip-native", action="store_true", help="skip the native sweep (C plugin) rows")
    ap.add_argument("--native-chunk", default='"auto"', metavar="N",
                    help='samples per native chunk (default "auto": the sweep\'s own, 16 per thread)')
    ap.add_argument("--c-threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--devices", type=int, nargs="*", default=None,
                    help="device counts for the scaling table (default 1, 2, 4, ... up to all; none: skip)")
    ap.add_argument("--scaling-batch", type=int, default=4096, help="samples per device (weak) or in all (strong)")
    ap.add_argument("--strong", action="store_true", help="strong scaling: the same total batch on every count")
    ap.add_argument("--host-devices", type=int, default=None,
                    help="CPU only: split the host into N XLA devices (sets XLA_FLAGS before JAX starts)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = ap.parse_args()

    if args.host_devices:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + f" --xla_force_host_platform_device_count={args.host_devices}").strip()
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=args.x64)
    import jax
    import mujoco
    import numpy as np

    from coexos_id.sweep import config as sweep_config
    from coexos_id.sweep import design, plan
    from coexos_id.sweep.execute import make_executor
    from coexos_id.sweep.metrics import metric_names

    devices = jax.devices()
    dev = devices[0]
    print(f"machine: {platform.node()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
          f"Python {platform.python_version()}; JAX {jax.__version__} on {len(devices)} x {dev.platform} "
          f"({dev.device_kind}); mujoco {mujoco.__version__}; {'float64' if args.x64 else 'float32'}")

    def config(n: int, backend: str = "mjx", chunk=None):
        text = CONFIG.format(n=n, seconds=args.seconds, substeps=args.substeps, x64=str(args.x64).lower(),
                             backend=backend, chunk=n if chunk is None else chunk)
        return sweep_config.parse_config(text, "benchmark")

    def peak_bytes() -> tuple[int, str]:
        try:
            stats = dev.memory_stats()
        except Exception:
            stats = None
        if stats and "peak_bytes_in_use" in stats:
            return int(stats["peak_bytes_in_use"]), "device peak"
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "process peak RSS"

    def timed(fn, repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())               # first call: transfers, allocator warm-up
        first = time.perf_counter() - t
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(fn())
            best = min(best, time.perf_counter() - t)
        return best, first

    def executor(n: int, devs):
        cfg = config(n)
        inputs = plan.build_inputs(cfg)
        pl = plan.plan_chunks(inputs, n, devs, n)
        t = time.perf_counter()
        ex = make_executor(inputs, pl, devs)
        return cfg, inputs, ex, time.perf_counter() - t

    results = {"machine": {"node": platform.node(), "cpus": os.cpu_count(), "jax": jax.__version__,
                           "platform": dev.platform, "device_kind": dev.device_kind, "n_devices": len(devices),
                           "mujoco": mujoco.__version__, "x64": args.x64, "seconds": args.seconds},
               "batches": [], "scaling": []}

    # --- MJX sweep program on all devices --------------------------------------------------
    rows = []
    steps_per_sample = None
    for b in ([] if args.skip_mjx else sorted(args.batches)):
        try:
            cfg, inputs, ex, t_compile = executor(b, devices)
        except sweep_config.SweepConfigError as e:
            print(f"batch {b}: does not fit: {e}")
            rows.append(dict(runner="MJX sweep", batch=b, steps_s=float("nan"), note="does not fit"))
            continue
        steps_per_sample = inputs.steps_per_sample
        values = design.design(cfg)
        padded = np.concatenate([values, np.repeat(values[-1:], ex.plan.padded_chunk - b, axis=0)])
        best, first = timed(lambda: ex.dispatch(padded), args.repeats)
        peak, peak_kind = peak_bytes()
        rows.append(dict(runner=f"MJX sweep program, {len(devices)} {dev.platform} device(s)", batch=b,
                         steps_s=b * steps_per_sample / best, compile_s=t_compile, first_call_s=first,
                         program_mib=(ex.compiled_bytes or 0) / 2**20, estimate_mib=ex.plan.per_device
                         * ex.plan.bytes_per_sample / 2**20, peak_mib=peak / 2**20, peak_kind=peak_kind))
        print(f"  MJX batch {b}: {rows[-1]['steps_s']:,.0f} steps/s (compile {t_compile:.1f} s)", flush=True)

    # --- C MuJoCo, bare MJCF, mujoco.rollout ------------------------------------------------
    if not args.skip_c:
        from mujoco import rollout as c_rollout

        from coexos_id.experiments import protocol
        from coexos_id.experiments import simulate as experiments
        sim = experiments.simulator("right", "male", args.substeps)
        m = sim.mj
        n_steps = steps_per_sample or int(round(args.seconds / sim.dt)) // args.substeps * args.substeps
        steps_per_sample = steps_per_sample or n_steps          # --skip-mjx: for the printed header
        d = mujoco.MjData(m)
        q0, _, _ = protocol.reference(protocol.experiment("III"), sim.dt)
        d.qpos[:] = np.asarray(sim.initial_qpos(q0[0]))
        mujoco.mj_forward(m, d)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state0 = np.zeros(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, state0, spec)
        datas = [mujoco.MjData(m) for _ in range(args.c_threads)]
        c_runs = {}
        for b in sorted(args.batches):
            sub = min(b, 1024)           # bounded output arrays; throughput is flat beyond a few per thread
            init = np.tile(state0, (sub, 1))
            def run_c(b=b, sub=sub, init=init):
                for start in range(0, b, sub):
                    k = min(sub, b - start)
                    c_rollout.rollout(m, datas, init[:k], nstep=n_steps)
            c_runs[b] = run_c
            best = best_of(run_c, args.repeats)
            rows.append(dict(runner=f"C mujoco.rollout, bare MJCF, {args.c_threads} threads", batch=b,
                             steps_s=b * n_steps / best))
            print(f"  C batch {b}: {rows[-1]['steps_s']:,.0f} steps/s", flush=True)

    if not (args.skip_c or args.skip_native):
        rows += native_rows(args, n_steps, config, c_runs)

    c_rate = {r["batch"]: r["steps_s"] for r in rows if r["runner"].startswith("C ")}
    if rows:
        print_batches(rows, c_rate, steps_per_sample)
    results["batches"] = rows

    # --- scaling over devices (issue 8) -------------------------------------------------------
    counts = args.devices
    if counts is None:
        counts = [k for k in (1, 2, 4, 8, 16, 32) if k <= len(devices)]
        if len(devices) not in counts:
            counts.append(len(devices))
    counts = sorted(set(counts))
    if counts == [1]:
        print("\nscaling over devices: one device only (on a CPU, try --host-devices N)")
    elif counts:
        bad = [k for k in counts if not 1 <= k <= len(devices)]
        if bad:
            sys.exit(f"--devices {bad}: {len(devices)} device(s) available")
        if 1 not in counts:
            counts = [1] + counts
        per = args.scaling_batch
        kmax = max(counts)
        total_max = per if args.strong else per * kmax
        values_all = design.design(config(total_max))
        mode = f"strong: {per} samples in all" if args.strong else f"weak: {per} samples per device"
        print(f"\nscaling over devices ({mode})")
        ref = None
        base_rate = None
        print(f"{'devices':>7s} {'samples':>8s} {'steps/s':>13s} {'efficiency':>10s} "
              f"{'max |diff|/scale vs 1 device':>30s}")
        for k in counts:
            n = per if args.strong else per * k
            try:
                cfg, inputs, ex, _ = executor(n, devices[:k])
            except sweep_config.SweepConfigError as e:
                print(f"{k:7d} {n:8d}  does not fit: {e}")
                continue
            vals = values_all[:n]
            padded = np.concatenate([vals, np.repeat(vals[-1:], ex.plan.padded_chunk - n, axis=0)])
            best, _ = timed(lambda: ex.dispatch(padded), args.repeats)
            out = np.asarray(jax.device_get(ex.dispatch(padded)[0]))[:n]
            rate = n * inputs.steps_per_sample / best
            if k == 1:
                # The one-device reference for every sample any count will run: chunks of the same program.
                chunks = [out] + [np.asarray(jax.device_get(ex.dispatch(values_all[s:s + n])[0]))
                                  for s in range(n, total_max, n)]
                ref = np.concatenate(chunks)[:total_max]
                base_rate = rate
            # largest difference relative to each metric's scale over the samples (float32: ~1e-6 is rounding)
            scale = np.nanmax(np.abs(ref[:n]), axis=0, keepdims=True) + 1e-30
            rel = np.nanmax(np.abs(out - ref[:n]) / scale, axis=0)          # (E, M)
            diff = float(np.nanmax(rel))
            worst = metric_names(cfg.metrics)[int(np.nanargmax(rel.max(axis=0)))] if diff > 0 else ""
            same_nan = bool(np.array_equal(np.isnan(out), np.isnan(ref[:n])))
            eff = rate / (base_rate * k) if base_rate else float("nan")     # ideal: k times one device
            flag = ("" if same_nan else "  (NaN pattern differs)") + (f"  ({worst})" if worst else "")
            print(f"{k:7d} {n:8d} {rate:13,.0f} {eff:10.3f} {diff:30.3g}{flag}")
            results["scaling"].append(dict(devices=k, samples=n, steps_s=rate, efficiency=eff, max_rel_diff=diff,
                                           worst_metric=worst,
                                           nan_pattern_equal=same_nan, mode="strong" if args.strong else "weak"))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
