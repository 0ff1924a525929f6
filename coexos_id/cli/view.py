"""``coexos-id view``: MuJoCo's viewer on the native engine, playing one of the paper's trials.

The model is ``physics.native.native_model`` with the parameter file (or the defaults) and the
trial's condition written in; the trial's reference (``experiments.protocol``, the options of
``coexos-id simulate``) goes into the plugin's ``ctrl`` step by step, paced to real time, inside
``mujoco.viewer.launch_passive``.  After the reference ends the last reference is held until the
window is closed.  ``--headless SECONDS`` steps the same loop without a window and unpaced (for
machines without a display, and for the tests) and prints a one-line summary.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from coexos_id.cli.trial_options import add_trial_arguments, trial_from_args

FRAME_S = 1.0 / 60.0          # viewer refresh
MAX_CATCH_UP_S = 0.1          # most simulated time stepped per frame when the loop falls behind


def register(sub) -> None:
    p = sub.add_parser("view", help="open MuJoCo's viewer on a trial simulated by the native engine",
                       description="Open mujoco.viewer on one of the paper's trials, simulated by the native "
                                   "engine (the C plugin) with a parameter file, its reference played in real time.")
    add_trial_arguments(p)
    p.add_argument("--headless", type=float, default=None, metavar="SECONDS",   # checked by run_view
                   help="no window: step SECONDS of simulated time as fast as possible and print a summary")
    p.set_defaults(run=run_view)


class Player:
    """One trial on the native engine: model, data, the reference as controls, and what it saw."""

    def __init__(self, spec, p, side: str = "right", sex: str = "male"):
        import mujoco

        from coexos_id.experiments import protocol
        from coexos_id.physics.forces import default_sim_config
        from coexos_id.physics.native import engine
        from coexos_id.physics.sim import Simulator

        self.mujoco = mujoco
        self.m = engine.native_model(side)
        engine.write_native_params(self.m, p, spec.condition(), default_sim_config(), sex)
        self.dt = float(self.m.opt.timestep)
        q, qd, _ = protocol.reference(spec, self.dt)
        self.ctrl = engine.controls(q, qd)
        qpos0 = np.asarray(Simulator(side, sex).initial_qpos(q[0]), dtype=float)
        self.d = mujoco.MjData(self.m)
        mujoco.mj_setState(self.m, self.d, engine.initial_state(self.m, qpos0), engine.STATE_SPEC)
        mujoco.mj_forward(self.m, self.d)
        self.tissue_slice = engine.sensor_slices(self.m)[1]
        self.steps = 0
        self.max_tissue_n = np.zeros(2)

    @property
    def trial_s(self) -> float:
        return self.ctrl.shape[0] * self.dt

    def step(self, n: int) -> None:
        """``n`` steps of the reference (its last row held once it ends)."""
        mj, m, d, last = self.mujoco, self.m, self.d, self.ctrl.shape[0] - 1
        for _ in range(n):
            d.ctrl[:] = self.ctrl[min(self.steps, last)]
            mj.mj_step(m, d)
            self.steps += 1
            f = d.sensordata[self.tissue_slice].reshape(2, 3)
            self.max_tissue_n = np.maximum(self.max_tissue_n, np.sqrt((f * f).sum(axis=1)))
        if not np.isfinite(d.qpos).all():
            raise FloatingPointError(f"the simulation diverged at t = {d.time:.3f} s (non-finite state); "
                                     "check the parameters")

    def summary(self, wall_s: float) -> str:
        t = self.steps * self.dt
        ua, fa = self.max_tissue_n
        return (f"simulated {t:.3f} s in {self.steps} steps of {self.dt * 1e3:g} ms ({wall_s:.2f} s wall, "
                f"{t / max(wall_s, 1e-9):.1f}x real time); max tissue force {ua:.2f} N (upper arm), "
                f"{fa:.2f} N (forearm)")

    def run_headless(self, seconds: float) -> str:
        t0 = time.perf_counter()
        self.step(round(seconds / self.dt))
        return self.summary(time.perf_counter() - t0)

    def run_viewer(self, clock=time.perf_counter, sleep=time.sleep) -> str:
        """Play the trial in ``mujoco.viewer`` in real time by ``clock`` (frames of FRAME_S; a lag
        beyond MAX_CATCH_UP_S is dropped, not caught up)."""
        import mujoco.viewer
        t0 = clock()
        with mujoco.viewer.launch_passive(self.m, self.d) as v:
            start = clock()
            while v.is_running():
                frame = clock()
                behind = (frame - start) - self.steps * self.dt
                n = int(min(behind, MAX_CATCH_UP_S) / self.dt)
                if behind > MAX_CATCH_UP_S:        # fell behind (window dragged, slow machine): drop it
                    start += behind - MAX_CATCH_UP_S
                with v.lock():
                    self.step(max(n, 0))
                v.sync()
                sleep(max(0.0, FRAME_S - (clock() - frame)))
        return self.summary(clock() - t0)


def _has_display() -> bool:
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def run_view(args) -> int:
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)
    from coexos_id.cli.errors import UserError

    if args.headless is not None and not 0.0 < args.headless <= 3600.0:
        raise UserError(f"--headless {args.headless:g}: SECONDS must be in (0, 3600]")
    if args.headless is None and not _has_display():
        raise UserError("no display to open the viewer on (DISPLAY is not set); "
                        "pass --headless SECONDS to step the trial without a window")
    from coexos_id.physics.native.library import LibraryError
    spec, p = trial_from_args(args)
    try:
        player = Player(spec, p, side=args.side)
    except LibraryError as e:
        raise UserError(str(e)) from None
    what = (f"Experiment {spec.experiment} ({args.side} arm, plane {spec.plane_deg:g} deg, elbow "
            f"{spec.elbow_deg:g} deg, locked {list(spec.locked) or 'none'}, strapped {list(spec.strapped)}; "
            f"trial {player.trial_s:.1f} s)")
    try:
        if args.headless is not None:
            print(f"view --headless: {what}: {player.run_headless(args.headless)}")
            return 0
        print(f"viewing {what}; close the window to stop ...", file=sys.stderr)
        print(f"view: {what}: {player.run_viewer()}")
    except FloatingPointError as e:
        raise UserError(str(e)) from None
    return 0
