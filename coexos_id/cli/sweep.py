"""Subcommands ``sweep`` and ``plot-sweep``: thin wrappers over :mod:`coexos_id.sweep.run`."""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    from coexos_id.cli.argtypes import number

    p = sub.add_parser("sweep", help="batch-simulate a parameter sweep (TOML) on every core or local device",
                       description="Run the sweep described by CONFIG (see fit/sweeps/*.toml) into DIR: "
                                   "DIR/results.parquet, one row per sample (parameters and metrics).")
    p.add_argument("config", type=Path, metavar="CONFIG.toml", help="the sweep's configuration (fit/sweeps/*.toml)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="a new or empty folder, or a sweep's own folder (--resume, --overwrite); nothing else")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--overwrite", action="store_true", help="delete a sweep already in DIR and start again")
    g.add_argument("--resume", action="store_true",
                   help="continue the sweep in DIR, skipping finished chunks (starts one if DIR has none)")
    p.add_argument("--chunk-size", type=number(integer=True, lo=1), default=None, metavar="N",
                   help="samples per call, all devices or threads together (default: run.chunk_size)")
    p.add_argument("--devices", type=number(integer=True, lo=1), default=None, metavar="N",
                   help="run.backend = mjx: use the first N devices (default all)")
    p.add_argument("--check", action="store_true",
                   help="check the configuration and print the plan (chunks, memory); compute nothing")
    p.add_argument("--distributed", action="store_true",
                   help="multi-host: call jax.distributed.initialize() first (see coexos_id/sweep/run.py)")
    p.set_defaults(run=run_sweep_cmd)

    p = sub.add_parser("plot-sweep", help="sensitivity plots of a finished sweep",
                       description="Spearman sensitivity matrix (CSV + PNG), metric-vs-parameter scatter and "
                                   "pairwise heat maps of the mean metric.")
    p.add_argument("dir", type=Path, metavar="DIR", help="a sweep directory (or its results.parquet)")
    p.add_argument("--out", type=Path, default=None, metavar="PLOTDIR", help="default DIR/plots")
    p.add_argument("--metrics", nargs="+", default=None, metavar="COLUMN",
                   help="metric columns, e.g. I.d3_max_m (default: headline metrics that vary)")
    p.add_argument("--params", nargs="+", default=None, metavar="NAME", help="parameter columns (default all)")
    p.add_argument("--bins", type=number(integer=True, lo=1, hi=1000), default=12, metavar="N",
                   help="heat-map bins per axis (default %(default)s)")
    p.add_argument("--overwrite", action="store_true", help="replace plots already in PLOTDIR")
    p.set_defaults(run=run_plot_cmd)


def _peek_x64(path: Path) -> bool:
    """``run.x64`` of a config, read before JAX starts (errors are reported by the full check)."""
    from coexos_id import fileio
    try:
        v = fileio.read_toml(path, "sweep file").get("run", {}).get("x64", False)
    except (OSError, ValueError, AttributeError):
        return False
    return v is True


def run_sweep_cmd(args) -> int:
    from coexos_id.cli.errors import UserError
    if args.chunk_size is not None and args.chunk_size < 1:
        raise UserError("--chunk-size must be >= 1")
    if args.distributed:
        import jax
        jax.distributed.initialize()
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=_peek_x64(args.config))
    import jax

    from coexos_id.sweep import config, design, plan
    from coexos_id.sweep import run as sweep
    try:
        cfg = config.load_config(args.config)
        inputs = plan.build_inputs(cfg)
        native = inputs.backend == "native"
        devices = jax.devices()
        if args.devices is not None:
            if native:
                raise UserError(f"--devices: {cfg.source} runs on the native engine (CPU threads, [run] backend = "
                                f"{cfg.run.backend!r}); set backend = \"mjx\" to run on JAX devices")
            if not 1 <= args.devices <= len(devices):
                raise UserError(f"--devices {args.devices}: {len(devices)} device(s) available")
            devices = devices[: args.devices]
        n = design.n_total(cfg)
        if args.check:
            pl = plan.plan_chunks(inputs, n, devices, args.chunk_size,
                                  key="--chunk-size" if args.chunk_size is not None else "run.chunk_size")
            where = (f"the native engine ({_threads()} thread(s))" if native
                     else f"{pl.n_devices} device(s) ({pl.per_device} per device)")
            print(f"{cfg.source}: ok. {n} samples x {len(cfg.experiments)} experiment(s), "
                  f"{inputs.steps_per_sample} simulation steps per sample")
            print(f"plan: {pl.n_chunks} chunk(s) of {pl.chunk_size} samples on {where}; about "
                  f"{pl.bytes_per_sample / 2**20:.3g} MiB per sample, {pl.usable_bytes_per_device / 2**30:.3g} GiB "
                  f"usable per {'host' if native else 'device'} ({pl.memory_source})")
            return 0
        mode = "resume" if args.resume else "overwrite" if args.overwrite else "new"
        where = (f"native engine, {_threads()} thread(s)" if native
                 else f"{len(devices)} device(s) ({devices[0].platform}); compiling")
        print(f"sweep {cfg.name!r}: {n} samples, {len(cfg.experiments)} experiment(s), {where} ...",
              file=sys.stderr, flush=True)
        res = sweep.run_sweep(cfg, args.out, mode=mode, devices=devices, chunk_size=args.chunk_size)
    except config.SweepConfigError as e:
        raise UserError(str(e)) from None
    if jax.process_index() == 0:
        n = res.plan.n_samples
        rate = f", {res.samples_per_s:,.1f} samples/s" if res.computed_chunks else ""
        print(f"wrote {res.table} ({n} samples); computed {len(res.computed_chunks)} chunk(s), "
              f"skipped {len(res.skipped_chunks)} finished{rate}")
    return 0


def _threads() -> int:
    from coexos_id.physics import backend
    return backend.default_threads(1 << 30)


def run_plot_cmd(args) -> int:
    from coexos_id.cli.errors import UserError
    from coexos_id.sweep import files, plots
    from coexos_id.sweep.config import SweepConfigError
    if args.bins < 1:
        raise UserError("--bins must be >= 1")
    try:
        table, meta = files.read_results(args.dir)
    except SweepConfigError as e:
        raise UserError(str(e)) from None
    base = args.dir if args.dir.is_dir() else args.dir.parent
    out = args.out or base / "plots"
    try:
        written = plots.plot_all(table, meta, out, metrics=args.metrics, params=args.params, bins=args.bins,
                                overwrite=args.overwrite)
    except (KeyError, ValueError) as e:
        raise UserError(str(e).strip("'\"")) from None
    for f in written:
        print(f"wrote {f}")
    return 0
