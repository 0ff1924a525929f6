"""Subcommands of the spine: kinematics, params, simulate, demo."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from coexos_id.cli.trial_options import add_trial_arguments, trial_from_args


MAX_ANGLES = 100_000


class _Default(float):
    """An option's default value, told apart from the same value given on the command line."""


def _range(text: str) -> np.ndarray:
    """``START:STOP:STEP`` [deg] -> the angles (argparse type; bad text is a usage error naming --phi)."""
    try:
        start, stop, step = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP:STEP in degrees, got {text!r}") from None
    if not all(np.isfinite((start, stop, step))):
        raise argparse.ArgumentTypeError(f"START, STOP and STEP must be finite numbers, got {text!r}")
    if step <= 0 or stop < start:
        raise argparse.ArgumentTypeError(f"need STEP > 0 and STOP >= START, got {text!r}")
    n = int(np.floor((stop - start) / step + 1e-9)) + 1
    if n > MAX_ANGLES:
        raise argparse.ArgumentTypeError(f"{text!r} gives {n} angles (at most {MAX_ANGLES}); use a larger STEP")
    return start + step * np.arange(n)


def add_backend_argument(p: argparse.ArgumentParser) -> None:
    """``--backend {auto,native,mjx}``: the simulation engine (``coexos_id.physics.backend``)."""
    from coexos_id.sweep.schema import BACKENDS      # physics.backend's, spelled where no engine is imported
    p.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="simulation engine: native (C plugin, all cores, no compile), mjx (JAX), "
                        "auto (default: native when JAX computes on the CPU)")


def register(sub) -> None:
    from coexos_id.model import kinematics as k

    from coexos_id.cli.argtypes import number

    p = sub.add_parser("kinematics", help="paper Eqs. 5-8: GH centre and passive displacements as CSV",
                       description="Print the paper's kinematics (Eqs. 5-8) as CSV on stdout: the GH centre "
                                   "(x0, y0, z0) and the passive displacements d1-d3 [mm] against the "
                                   "elevation angle phi [deg]. Negative angles: --phi -30:0:10 works.")
    p.add_argument("--phi", type=_range, default=_range("0:120:5"), metavar="START:STOP:STEP",
                   help=f"elevation angles [deg], within {k.PHI_RANGE_DEG[0]:g}..{k.PHI_RANGE_DEG[1]:g} "
                        f"(default 0:120:5)")
    p.add_argument("--l0", type=number("mm", lo=k.L0_RANGE_MM[0], hi=k.L0_RANGE_MM[1]), default=k.L0_MM,
                   metavar="MM", help="initial |SG| [mm] (default %(default)g)")
    p.add_argument("--d0", type=number("mm", lo=k.D0_RANGE_MM[0], hi=k.D0_RANGE_MM[1]), default=k.D0_MM,
                   metavar="MM", help="R2 above the GH [mm] (default %(default)g)")
    p.add_argument("--l2", type=number("mm", lo=k.L2_RANGE_MM[0], hi=k.L2_RANGE_MM[1]), default=k.L2_MM,
                   metavar="MM", help="GH to upper-arm rotation [mm] (default %(default)g)")
    p.add_argument("--phi0", type=number("deg", lo=k.PHI_RANGE_DEG[0], hi=k.PHI_RANGE_DEG[1]), default=k.PHI0_DEG,
                   metavar="DEG", help="initial angle of Eq. 8 [deg] (default %(default)g)")
    p.add_argument("--reading", choices=k.READINGS, default=k.READING_SIGN_CORRECTED,
                   help="reading of Eq. 7's ground link (default %(default)s; see coexos_id/model/kinematics.py)")
    p.set_defaults(run=run_kinematics)

    p = sub.add_parser("params", help="write or list the default parameter set, or check a parameter file",
                       description="Write a complete parameter file of the defaults (to edit), list every "
                                   "parameter with its unit, or check a parameter file (every problem at once).")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--defaults", type=Path, metavar="FILE.json", help="write the default parameters to FILE.json")
    g.add_argument("--list", action="store_true", help="print every parameter name with its unit")
    g.add_argument("--check", type=Path, metavar="FILE.json", help="validate a parameter file")
    p.add_argument("--overwrite", action="store_true", help="with --defaults: replace FILE.json if it exists")
    p.set_defaults(run=run_params)

    p = sub.add_parser("simulate", help="simulate one trial of the paper's protocol, or a session file as a "
                                        "dataset, and write it",
                       description="Simulate one trial of the paper's protocol (Experiments I-IV) with the "
                                   "default or given parameters and write it as a trial file (Parquet).  With "
                                   "--session FILE.toml (coexos-id design): every trial of the session for one "
                                   "participant (P01: the parameters' set-up), through the sensor models (noise, "
                                   "biases, delays), written as a dataset folder that `validate` accepts and `fit` "
                                   "fits.")
    add_trial_arguments(p)
    p.set_defaults(experiment=None)             # "I" unless --session gives the task (then none may be given)
    for a in p._actions:                        # a default --speed is told from a given one
        if a.dest == "speed":
            a.default = _Default(a.default)
    p.add_argument("--session", type=Path, default=None, metavar="FILE.toml",
                   help="simulate every trial of this session file into the dataset folder --out DIR, instead "
                        "of one paper trial (--experiment ... --speed)")
    p.add_argument("--seed", type=number("seed", lo=0, hi=2**63 - 1, integer=True), default=0,
                   help="with --session: seed of the sensor models' noise, biases and delays (default %(default)s)")
    p.add_argument("--timestep", type=number("s", lo=1e-4, hi=1e-3), default=None, metavar="S",
                   help="with --session: simulation step, 1 ms divided by a whole number (default 0.00025, "
                        "simulate-cohort's; it logs at 1 kHz and samples that log at 100 Hz)")
    p.add_argument("--x64", action="store_true", help="simulate in float64 (MJX; the native engine always is; "
                                                      "--session always does)")
    add_backend_argument(p)
    p.add_argument("--out", type=Path, required=True, metavar="TRIAL.parquet",
                   help="the trial file to write (with --session: the dataset folder DIR)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace TRIAL.parquet if it exists (with --session: a dataset folder this command wrote)")
    p.set_defaults(run=run_simulate)

    p = sub.add_parser("demo", help="end-to-end run on the bundled data: fit a participant, report, control",
                       description="Fit a bundled participant as a new patient, write the report, run the "
                                   "compensation controller against the simulated device, and print fitted "
                                   "values against the truth.")
    p.add_argument("--out", type=Path, default=Path("out/demo"), metavar="DIR",
                   help="folder for everything written (default %(default)s)")
    p.add_argument("--participant", default=None, metavar="ID", help="bundled participant to fit (default: first)")
    p.add_argument("--control-seconds", type=number("s", gt=0, hi=3600), default=10.0, metavar="S",
                   help="seconds of simulated control (default %(default)g)")
    p.set_defaults(run=run_demo)


def run_kinematics(args) -> int:
    from coexos_id.cli.errors import UserError
    from coexos_id.model import kinematics as k
    try:
        table = k.kinematics_table(args.phi, args.l0, args.d0, args.l2, args.phi0, args.reading)
    except ValueError as e:
        raise UserError(f"{e} (see coexos-id kinematics -h)") from None
    cols = list(table)
    rows = np.stack([np.asarray(table[c], dtype=float) for c in cols], axis=1)
    out = sys.stdout
    out.write(",".join(cols) + "\n")
    for r in rows:
        out.write(",".join(f"{v:.4f}" for v in r) + "\n")
    return 0


def run_params(args) -> int:
    from coexos_id.model import paramfile, params, units
    if args.list:
        for n in params.flat_names():
            print(f"{n}\t{units.unit_of(n)}")
        return 0
    if args.check:
        paramfile.load(args.check)
        print(f"{args.check}: ok ({len(params.flat_names())} parameters)")
        return 0
    paramfile.save(params.default_params(), args.defaults, overwrite=args.overwrite)
    print(f"wrote {args.defaults}")
    return 0


def run_simulate(args) -> int:
    if args.session is not None:
        return run_simulate_session(args)
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=args.x64)
    from coexos_id.cli.errors import UserError
    from coexos_id.data import trialio
    from coexos_id.experiments import simulate as experiments
    args.experiment = args.experiment or "I"
    if args.timestep is not None:
        raise UserError("--timestep is for --session; one paper trial simulates at the model's 1 ms")
    if args.out.exists() and not args.overwrite:
        raise UserError(f"{args.out} exists; pass --overwrite to replace it")
    spec, p = trial_from_args(args)
    print(f"simulating Experiment {spec.experiment}: plane {spec.plane_deg:g} deg, elbow {spec.elbow_deg:g} deg, "
          f"locked {list(spec.locked) or 'none'}, strapped {list(spec.strapped)} ...", file=sys.stderr)
    sim, traj, phase = experiments.simulate(spec, p, side=args.side, backend=args.backend)
    cols = experiments.trial_columns(sim, traj)
    meta = experiments.trial_meta(spec, sim, source="coexos-id simulate",
                                  params_file=str(args.params) if args.params else "defaults")
    trialio.write_trial(args.out, cols, meta, overwrite=args.overwrite)
    for line in experiments.summarize(sim, traj, phase).lines():
        print(line)
    print(f"wrote {args.out} ({traj.time_s.size} samples at {1 / sim.log_dt:g} Hz)")
    return 0


def run_simulate_session(args) -> int:
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)
    from coexos_id.cli.errors import UserError
    from coexos_id.data import cohort, session_dataset
    from coexos_id.experiments import session_plan
    from coexos_id.model import paramfile, params
    given = [o for o, v in (("--experiment", args.experiment), ("--plane", args.plane), ("--elbow", args.elbow))
             if v is not None] + (["--released"] if args.released else []) + (
        [] if isinstance(args.speed, _Default) else ["--speed"])
    if given:
        raise UserError(f"--session gives the trials; {', '.join(given)} cannot be used with it")
    try:
        session = session_plan.load_session(args.session)
    except session_plan.SessionError as e:
        raise UserError(str(e)) from None
    p = paramfile.load(args.params) if args.params else params.default_params()
    try:
        out = session_dataset.simulate_session(
            session, p, args.out, session_file=args.session.name, side=args.side, seed=args.seed,
            backend=args.backend, overwrite=args.overwrite, params_file=str(args.params or "defaults"),
            progress=cohort.stderr_progress,
            timestep_s=cohort.CohortConfig.timestep_s if args.timestep is None else args.timestep)
    except (ValueError, FloatingPointError) as e:
        raise UserError(str(e)) from None
    print(f"wrote {out} (participant P01, {len(session.trials)} trial(s), {session.duration_s:.1f} s; "
          f"`coexos-id validate {out}`, `coexos-id fit {out}`)")
    return 0


def run_demo(args) -> int:
    from coexos_id import demo
    return demo.run(args.out, args.participant, args.control_seconds)
