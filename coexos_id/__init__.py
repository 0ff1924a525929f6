"""coexos-id: identify, sweep and control the Co-Exos exoskeleton model.

The package's folders are its architecture; data flows down the list::

    model/        names, parameters, anthropometry, kinematics, MJCF -> MuJoCo/MJX
    physics/      the force laws (one law, NumPy and JAX), the MJX step and rollout, the native C plugin
    experiments/  the paper's protocol, simulated experiments, sensor models
    data/         datasets (schema, manifest, validation), CSV import, alignment, trial files, cohorts
    identify/     fitting: residuals, optimisation, uncertainty, multiple shooting, results, report
    sweep/        batch simulation: config, plan and run, metrics, plots
    control/      the controller over CANopen CiA 402 and the simulated device (no JAX)
    cli/          the ``coexos-id`` command line

``fileio`` holds the file writing every layer shares; ``jaxsetup`` the JAX process settings.
"""
