"""Subcommands of the data layer: validate, import-csv, simulate-cohort, plot."""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    from coexos_id.cli.basics import add_backend_argument
    from coexos_id.data import cohort
    from coexos_id.experiments import protocol
    from coexos_id.model import names

    p = sub.add_parser("validate", help="check a dataset (manifest + trial files); lists every problem")
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset directory (holds manifest.json)")
    p.set_defaults(run=run_validate)

    p = sub.add_parser("import-csv", help="convert a lab CSV export into a trial of a dataset (mapping file)")
    p.add_argument("csv", type=Path, metavar="CSV")
    p.add_argument("--mapping", type=Path, required=True, metavar="MAP.toml",
                   help="column mapping (datasets/README.md, 'Importing CSV')")
    p.add_argument("--dataset", type=Path, required=True, metavar="DIR", help="dataset to add the trial to "
                   "(created if missing)")
    p.add_argument("--trial-id", required=True, metavar="ID")
    p.add_argument("--participant", required=True, metavar="ID")
    p.add_argument("--experiment", choices=protocol.EXPERIMENTS, required=True)
    p.add_argument("--plane", type=float, default=None, metavar="DEG", help="plane of elevation (default 90)")
    p.add_argument("--elbow", type=float, default=None, metavar="DEG", help="elbow angle alpha (180 = extended)")
    p.add_argument("--released", action="store_true", help="Experiment IV with the passive joints released")
    p.add_argument("--locked", default=None, metavar="J,J", help="override the locked passive joints "
                   "(comma-separated, '' for none)")
    p.add_argument("--strapped", default=None, metavar="CUFF,CUFF", help="override the strapped cuffs")
    p.add_argument("--sample-rate", type=float, default=None, metavar="HZ",
                   help="nominal sample rate (default: from the time column)")
    p.add_argument("--align", action="store_true", help="shift streams whose delay was reliably estimated "
                   "(from a sync column) onto the encoders' clock")
    g = p.add_argument_group("a new participant (only if the manifest does not have it)")
    g.add_argument("--side", choices=names.SIDES)
    g.add_argument("--sex", choices=names.SEXES)
    g.add_argument("--height", type=float, metavar="M", help="stature [m]")
    g.add_argument("--weight", type=float, metavar="KG", help="body mass [kg]")
    g.add_argument("--l0", type=float, metavar="M", help="|SG| at phi = 0 [m] (paper: 0.18)")
    p.add_argument("--overwrite", action="store_true", help="replace a trial of the same id")
    p.set_defaults(run=run_import_csv)

    p = sub.add_parser("simulate-cohort", help="simulate the paper's protocol for N participants with known "
                                               "parameters: DIR/dataset + DIR/truth.json")
    p.add_argument("--participants", type=int, required=True, metavar="N")
    p.add_argument("--seed", type=int, required=True, metavar="S")
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--protocol", choices=sorted(cohort.PROTOCOLS), default="paper",
                   help="paper: 10 trials per participant (I; II at 0/45/90; III at 150/120/90; IV x3); "
                        "short: 6 (I, II 90, III 120, IV x3)")
    p.add_argument("--sample-rate", type=float, default=cohort.CohortConfig.sample_rate_hz, metavar="HZ")
    p.add_argument("--speed", type=float, default=cohort.CohortConfig.speed_deg_s, metavar="DEG_S",
                   help="mean elevation speed (default %(default)s; the trial length scales with 1/speed)")
    p.add_argument("--female-fraction", type=float, default=0.0, metavar="F")
    p.add_argument("--ideal-sensors", action="store_true", help="no noise, bias, quantisation or delays")
    p.add_argument("--exact-measurements", action="store_true",
                   help="the manifest's anthropometrics equal the truth (no measurement error)")
    add_backend_argument(p)
    p.add_argument("--batch", choices=("auto", "loop", "vmap"), default="auto",
                   help="MJX only: vmap participants on an accelerator, loop on a CPU (auto); the native "
                        "engine runs every participant x trial as a lane of one call")
    p.add_argument("--name", default="synthetic cohort")
    p.add_argument("--overwrite", action="store_true", help="replace DIR/dataset and DIR/truth.json")
    p.set_defaults(run=run_simulate_cohort)

    p = sub.add_parser("plot", help="draw d1-d3 against the elevation angle and the torques of one trial")
    p.add_argument("trial", type=Path, metavar="TRIAL", help="trial file (.parquet)")
    p.add_argument("--out", type=Path, default=None, metavar="PNG", help="default: TRIAL's name with .png, here")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(run=run_plot)


def run_validate(args) -> int:
    from coexos_id.data import datasets, manifest
    problems = datasets.validate(args.dataset)
    for prob in problems:
        print(prob)
    if problems:
        files = {p.file for p in problems}
        print(f"{args.dataset}: {len(problems)} problem(s) in {len(files)} file(s)", file=sys.stderr)
        return 1
    m, _ = manifest.read_manifest(args.dataset)
    print(f"{args.dataset}: ok ({len(m.participants)} participant(s), {len(m.trials)} trial(s))")
    return 0


def _names(text: str | None):
    if text is None:
        return None
    return tuple(x.strip() for x in text.split(",") if x.strip())


def run_import_csv(args) -> int:
    from coexos_id.cli.errors import UserError
    from coexos_id.data import csv_import, manifest, schema
    from coexos_id.experiments import protocol
    kw = {}
    if args.locked is not None:
        kw["locked"] = _names(args.locked)
    if args.strapped is not None:
        kw["strapped"] = _names(args.strapped)
    if args.released and args.experiment != "IV":
        raise UserError("--released applies to Experiment IV only")
    try:
        spec = protocol.experiment(args.experiment, args.plane, args.elbow,
                                   released=True if args.released else None, **kw)
    except ValueError as e:
        raise UserError(str(e)) from None
    given = [args.side, args.sex, args.height, args.weight, args.l0]
    new = None
    if any(v is not None for v in given):
        if any(v is None for v in given):
            raise UserError("a new participant needs all of --side, --sex, --height, --weight and --l0")
        new = schema.ParticipantInfo(args.participant, args.side, args.sex, args.height, args.weight, args.l0)
        _, probs = manifest.parse_participant(
            {"id": new.id, "side": new.side, "sex": new.sex, "height_m": new.height_m,
             "weight_kg": new.weight_kg, "l0_m": new.l0_m}, "participant", "command line")
        if probs:
            raise UserError("; ".join(str(p) for p in probs))
    req = csv_import.ImportRequest(args.dataset, args.trial_id, args.participant, spec, new,
                                     args.sample_rate, args.align, args.overwrite)
    info, imp = csv_import.import_csv(args.csv, args.mapping, req)
    print(f"imported {args.csv} -> {args.dataset / info.file}: {imp.columns['time_s'].size} samples at "
          f"{imp.sample_rate_hz:g} Hz")
    for s, e in imp.estimates.items():
        state = ("applied" if imp.applied.get(s) else "not applied (use --align)") if e.reliable \
            else "indicative only, not applied (no sync column: see datasets/README.md)"
        print(f"  stream {s!r}: delay {e.delay_s * 1e3:+.2f} ms vs the encoders [{e.method}, r2 {e.r2:.4f}] -- {state}")
    if imp.trimmed_rows != (0, 0):
        print(f"  trimmed {imp.trimmed_rows[0]} row(s) at the start and {imp.trimmed_rows[1]} at the end")
    return 0


def run_simulate_cohort(args) -> int:
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)
    from coexos_id.cli.errors import UserError
    from coexos_id.data import cohort, population
    from coexos_id.experiments import sensors
    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"{args.out} is a file; --out names a directory")
    try:
        cfg = cohort.CohortConfig(
            participants=args.participants, seed=args.seed, sample_rate_hz=args.sample_rate,
            protocol=cohort.PROTOCOLS[args.protocol], speed_deg_s=args.speed, female_fraction=args.female_fraction,
            sensors=sensors.SensorModel.ideal() if args.ideal_sensors else sensors.SensorModel(),
            measurement=(population.MeasurementError.exact() if args.exact_measurements
                         else population.MeasurementError()),
            name=args.name)
        for plan in cfg.protocol:
            cfg.spec(plan)
    except ValueError as e:
        raise UserError(str(e)) from None
    try:
        res = cohort.simulate_cohort(cfg, args.out, overwrite=args.overwrite, batch=args.batch,
                                     backend=args.backend, progress=cohort.stderr_progress)
    except FloatingPointError as e:
        raise UserError(str(e)) from None
    print(f"wrote {res.dataset} ({cfg.participants} participant(s), {res.n_trials} trial(s)) and {res.truth} "
          f"in {res.seconds:.0f} s")
    return 0


def run_plot(args) -> int:
    from coexos_id.cli.errors import UserError
    from coexos_id.data import plotting, trialio, validate
    cols, meta = trialio.read_trial(args.trial)
    missing = [c for c in trialio.REQUIRED if c not in cols]
    if missing:
        hints = [f"{c}: {validate.column_unit_hint(c)}" for c in cols if validate.column_unit_hint(c)]
        raise UserError(f"{args.trial}: missing column(s) {missing}" + (f" ({'; '.join(hints)})" if hints else ""))
    out = args.out or Path(args.trial.name).with_suffix(".png")
    plotting.plot_trial(cols, meta, out, title=meta.get("trial", args.trial.stem), overwrite=args.overwrite)
    print(f"wrote {out}")
    return 0
