"""Subcommands of the data layer: validate, import-csv, simulate-cohort, plot."""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("validate", help="check a dataset (manifest + trial files); lists every problem",
                       description="Check a dataset folder (manifest.json and every trial file) and list every "
                                   "problem with its file, field or column and rows; exit 1 if any.")
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset directory (holds manifest.json)")
    p.set_defaults(run=run_validate)

    _add_import_csv(sub)
    _add_add_trial(sub)
    _add_simulate_cohort(sub)

    p = sub.add_parser("plot", help="draw d1-d3 against the elevation angle and the torques of one trial",
                       description="Draw the passive displacements d1-d3 against the elevation angle "
                                   "(hysteresis loops) and the drive torques of one trial file, as a PNG.")
    p.add_argument("trial", type=Path, metavar="TRIAL", help="trial file (.parquet)")
    p.add_argument("--out", type=Path, default=None, metavar="PNG", help="default: TRIAL's name with .png, here")
    p.add_argument("--overwrite", action="store_true", help="replace PNG if it exists")
    p.set_defaults(run=run_plot)


def _add_import_csv(sub) -> None:
    from coexos_id.cli.argtypes import number
    from coexos_id.data.manifest import ELBOW_RANGE_DEG, PLANE_RANGE_DEG
    from coexos_id.experiments import protocol

    p = sub.add_parser("import-csv", help="convert a lab CSV export into a trial of a dataset (mapping file)",
                       description="Convert a lab system's CSV export into a trial file of a dataset through a "
                                   "column mapping (datasets/README.md, 'Importing CSV'), and add it to the "
                                   "dataset's manifest. Nothing is written unless the whole trial is valid.")
    p.add_argument("csv", type=Path, metavar="CSV", help="the CSV export to import")
    p.add_argument("--mapping", type=Path, required=True, metavar="MAP.toml",
                   help="column mapping (datasets/README.md, 'Importing CSV')")
    p.add_argument("--dataset", type=Path, required=True, metavar="DIR", help="dataset to add the trial to "
                   "(created if missing)")
    p.add_argument("--trial-id", required=True, metavar="ID", help="the new trial's id (letters, digits, _ - .)")
    p.add_argument("--participant", required=True, metavar="ID", help="the participant's id in the manifest")
    p.add_argument("--experiment", choices=protocol.EXPERIMENTS, required=True, help="the paper's experiment")
    p.add_argument("--plane", type=number("plane of elevation, deg", lo=PLANE_RANGE_DEG[0], hi=PLANE_RANGE_DEG[1]),
                   default=None, metavar="DEG", help="plane of elevation, -30..135 (default: the experiment's, 90)")
    p.add_argument("--elbow", type=number("elbow angle, deg", lo=ELBOW_RANGE_DEG[0], hi=ELBOW_RANGE_DEG[1]),
                   default=None, metavar="DEG", help="elbow angle alpha, 30..180, 180 = extended "
                                                     "(default: the experiment's)")
    p.add_argument("--released", action="store_true", help="Experiment IV with the passive joints released")
    p.add_argument("--locked", default=None, metavar="J,J", help="override the locked passive joints "
                   "(comma-separated, '' for none)")
    p.add_argument("--strapped", default=None, metavar="CUFF,CUFF", help="override the strapped cuffs "
                   "(comma-separated)")
    p.add_argument("--sample-rate", type=number("Hz", gt=0, hi=1e6), default=None, metavar="HZ",
                   help="nominal sample rate (default: from the time column)")
    p.add_argument("--align", action="store_true", help="shift streams whose delay was reliably estimated "
                   "(from a sync column) onto the encoders' clock")
    _add_participant_options(p)
    p.set_defaults(run=run_import_csv)


def _add_participant_options(p) -> None:
    from coexos_id.cli.argtypes import number
    from coexos_id.model import names
    g = p.add_argument_group("a new participant (only if the manifest does not have it)")
    g.add_argument("--side", choices=names.SIDES, help="the arm in the exoskeleton")
    g.add_argument("--sex", choices=names.SEXES, help="for the anthropometric tables (de Leva 1996)")
    g.add_argument("--height", type=number("m"), metavar="M", help="stature [m]")
    g.add_argument("--weight", type=number("kg"), metavar="KG", help="body mass [kg]")
    g.add_argument("--l0", type=number("m"), metavar="M", help="|SG| at phi = 0 [m] (paper: 0.18)")
    p.add_argument("--overwrite", action="store_true", help="replace a trial of the same id")


def _add_add_trial(sub) -> None:
    p = sub.add_parser("add-trial", help="add a trial file the tool wrote (a control session's, import-can's) "
                                         "to a dataset",
                       description="Add a trial file written by coexos-id (a controlled session's trial.parquet, "
                                   "import-can's or simulate's output) to a dataset: copied to DIR/trials/ID.parquet "
                                   "and listed in the manifest with the set-up its metadata records (experiment or "
                                   "designed session trial, plane, elbow, locks, cuffs, sample rate). Nothing is "
                                   "written unless the whole trial and the resulting manifest are valid.")
    p.add_argument("trial", type=Path, metavar="TRIAL", help="the trial file (.parquet)")
    p.add_argument("--dataset", type=Path, required=True, metavar="DIR", help="dataset to add the trial to "
                   "(created if missing)")
    p.add_argument("--trial-id", required=True, metavar="ID", help="the trial's id in the dataset")
    p.add_argument("--participant", required=True, metavar="ID", help="the participant's id in the manifest")
    _add_participant_options(p)
    p.set_defaults(run=run_add_trial)


def _add_simulate_cohort(sub) -> None:
    from coexos_id.cli.argtypes import number
    from coexos_id.cli.basics import add_backend_argument
    from coexos_id.data import cohort

    p = sub.add_parser("simulate-cohort", help="simulate the paper's protocol for N participants with known "
                                               "parameters: DIR/dataset + DIR/truth.json",
                       description="Draw N participants from the population model, simulate the paper's protocol "
                                   "for each with sensor models, and write a dataset (DIR/dataset) with the "
                                   "parameters that generated it (DIR/truth.json): fit data with known truth.")
    p.add_argument("--participants", type=number(integer=True, lo=1, hi=10000), required=True, metavar="N",
                   help="number of participants")
    p.add_argument("--seed", type=number(integer=True, lo=0), required=True, metavar="S", help="random seed")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write dataset/ and truth.json")
    p.add_argument("--protocol", choices=sorted(cohort.PROTOCOLS), default="paper",
                   help="default paper: 10 trials per participant (I; II at 0/45/90; III at 150/120/90; IV x3); "
                        "short: 6 (I, II 90, III 120, IV x3)")
    p.add_argument("--sample-rate", type=number("Hz", gt=0, hi=1e5), default=cohort.CohortConfig.sample_rate_hz,
                   metavar="HZ", help="logged sample rate (default %(default)g)")
    p.add_argument("--speed", type=number("deg/s", gt=0, hi=1000), default=cohort.CohortConfig.speed_deg_s,
                   metavar="DEG_S", help="mean elevation speed (default %(default)s; the trial length scales "
                                         "with 1/speed)")
    p.add_argument("--timestep", type=number("s", lo=1e-4, hi=1e-3), default=cohort.CohortConfig.timestep_s,
                   metavar="S", help="simulation step: 1 ms divided by a whole number (it logs at 1 kHz; "
                                     "default %(default)g s; 0.001 runs 4x faster, its torques up to 2.5x the "
                                     "sensor's noise off where a ramp starts or stops)")
    p.add_argument("--female-fraction", type=number(lo=0, hi=1), default=0.0, metavar="F",
                   help="fraction of female participants, 0..1 (default %(default)g)")
    p.add_argument("--ideal-sensors", action="store_true", help="no noise, bias, quantisation or delays")
    p.add_argument("--exact-measurements", action="store_true",
                   help="the manifest's anthropometrics equal the truth (no measurement error)")
    add_backend_argument(p)
    p.add_argument("--batch", choices=("auto", "loop", "vmap"), default="auto",
                   help="MJX only: vmap participants on an accelerator, loop on a CPU (default auto); the native "
                        "engine runs every participant x trial as a lane of one call")
    p.add_argument("--name", default="synthetic cohort", help="the dataset's name (default %(default)r)")
    p.add_argument("--overwrite", action="store_true", help="replace DIR/dataset and DIR/truth.json")
    p.set_defaults(run=run_simulate_cohort)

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


def _new_participant(args):
    """The participant the options describe (None without them); all five or none."""
    from coexos_id.cli.errors import UserError
    from coexos_id.data import manifest, schema
    given = [args.side, args.sex, args.height, args.weight, args.l0]
    if all(v is None for v in given):
        return None
    if any(v is None for v in given):
        raise UserError("a new participant needs all of --side, --sex, --height, --weight and --l0")
    new = schema.ParticipantInfo(args.participant, args.side, args.sex, args.height, args.weight, args.l0)
    _, probs = manifest.parse_participant(
        {"id": new.id, "side": new.side, "sex": new.sex, "height_m": new.height_m,
         "weight_kg": new.weight_kg, "l0_m": new.l0_m}, "participant", "command line")
    if probs:
        raise UserError("; ".join(str(p) for p in probs))
    return new


def run_add_trial(args) -> int:
    from coexos_id.data import dataset_add
    new = _new_participant(args)
    info, meta = dataset_add.add_trial_file(
        args.trial, lambda setup: dataset_add.ImportRequest(args.dataset, args.trial_id, args.participant, setup,
                                                            new, overwrite=args.overwrite))
    what = f"session {meta['session']}" if meta.get("session") else f"Experiment {info.experiment}"
    print(f"added {args.trial} -> {args.dataset / info.file} ({what}; locked {list(info.locked) or 'none'}, "
          f"strapped {list(info.strapped)}, {info.sample_rate_hz:g} Hz)")
    return 0


def run_import_csv(args) -> int:
    from coexos_id.cli.errors import UserError
    from coexos_id.data import csv_import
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
    req = csv_import.ImportRequest(args.dataset, args.trial_id, args.participant, spec, _new_participant(args),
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
            timestep_s=args.timestep,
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
    import numpy as np

    from coexos_id.cli.errors import UserError
    from coexos_id.data import plotting, trialio, validate
    cols, meta = trialio.read_trial(args.trial)
    missing = [c for c in trialio.REQUIRED if c not in cols]
    if missing:
        hints = [f"{c}: {validate.column_unit_hint(c)}" for c in cols if validate.column_unit_hint(c)]
        raise UserError(f"{args.trial}: missing column(s) {missing}" + (f" ({'; '.join(hints)})" if hints else ""))
    t = cols[trialio.TIME]
    if int(np.isfinite(t).sum()) < 2:
        raise UserError(f"{args.trial}: {t.size} row(s) with a finite time; a plot needs at least 2 "
                        f"(check it with `coexos-id validate` on its dataset)")
    out = args.out or Path(args.trial.name).with_suffix(".png")
    plotting.plot_trial(cols, meta, out, title=meta.get("trial", args.trial.stem), overwrite=args.overwrite)
    print(f"wrote {out}")
    return 0
