"""The native engine (C plugin ``coexos.physics``) against the tests' C oracle; state, threads, the library,
the scene, ``view``.  Parity with MJX over whole trials is in ``test_parity.py``.

Deviations are measured relative to each quantity's largest magnitude over the trial
(``max|native - other| / max|other|``); float64 throughout.
"""

import contextlib
import copy
import dataclasses
import os
import subprocess
import sys

import mujoco
import numpy as np
import c_reference
import pytest
from conftest import SUBSTEPS, fast_reference

from coexos_id.cli import main as cli
from coexos_id.model import names
from coexos_id.physics.native import build, library, scene
from coexos_id.physics.native import engine as native
from coexos_id.physics.sim import Simulator

REL = 1e-9
FIELDS = ("qpos", "qvel", "torque_sensor_nm", "tissue_force_n")
# Every experiment's condition: I (P1/P2 locked, upper arm only), II (upper arm, released),
# III (both cuffs, released), IV locked and IV released.
CASES = (("I", {}), ("II", {}), ("III", {}), ("IV", {}), ("IV", {"released": True}))


def rel_dev(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def native_rollout(sim, p, cond, q_ref, qd_ref, cfg, m):
    """One trial on the native model ``m`` (written in place): ``backend.rollout_lanes`` without its pool."""
    n = q_ref.shape[0] // sim.substeps * sim.substeps
    q_ref, qd_ref = np.asarray(q_ref[:n], float), np.asarray(qd_ref[:n], float)
    native.write_native_params(m, p, cond, cfg, sim.sex)
    z0 = native.initial_state(m, sim.initial_qpos(q_ref[0], np))
    states, sens = native.rollout_batch(m, z0, native.controls(q_ref, qd_ref)[None], nthread=1)
    return native.trajectory_from(m, z0, states[0], sens[0], q_ref, sim.substeps)


def assert_traj_close(nat, other, rel=REL):
    devs = {f: rel_dev(getattr(nat, f), getattr(other, f)) for f in FIELDS}
    assert all(np.asarray(getattr(nat, f)).shape == np.asarray(getattr(other, f)).shape for f in FIELDS)
    assert max(devs.values()) < rel, devs


@pytest.fixture(scope="module")
def sims(sim):
    return {"right": sim, "left": Simulator("left", "male", substeps=SUBSTEPS)}


@pytest.fixture(scope="module")
def models(sims):
    return {side: native.native_model_for(s) for side, s in sims.items()}


@pytest.mark.parametrize("side", ("right", "left"))
@pytest.mark.parametrize("case", CASES, ids=["I", "II", "III", "IV-locked", "IV-released"])
def test_native_matches_the_c_oracle_over_a_whole_trial(sims, models, side, case, default_params, sim_config):
    """Native vs C MuJoCo stepped with the JAX force law from Python (``c_reference.rollout_c``) over
    every phase of a trial (3.85 s: settle, ramps, holds, return), every condition, both arms: the
    plugin computes the force law exactly (against MJX: test_parity.py)."""
    experiment, kw = case
    sim = sims[side]
    spec, q, qd = fast_reference(sim, experiment, seconds=60.0, elbow_deg=150.0, **kw)
    assert q.shape[0] * sim.dt > 3.8                      # the whole trial (fast_reference cuts at 60 s)
    cond = spec.condition()
    c = c_reference.rollout_c(sim, default_params, cond, q, qd, sim_config)
    nat = native_rollout(sim, default_params, cond, q, qd, sim_config, models[side])
    # Until the sliders' first breakaways the two agree to rounding; each stick-slip transition then
    # amplifies a rounding difference about 100-fold (measured: 1e-15 -> 1e-13 -> 1e-11 -> 1e-9 over
    # Experiment I's 3.85 s), as it would between any two implementations of the same friction law.
    first = int(round(1.0 / sim.log_dt))
    assert_traj_close(dataclasses.replace(nat, **{f: getattr(nat, f)[:first] for f in FIELDS}),
                      dataclasses.replace(c, **{f: getattr(c, f)[:first] for f in FIELDS}), rel=1e-12)
    assert_traj_close(nat, c, rel=1e-6)
    # not vacuous: the drives carry load, exactly the strapped cuffs transmit force, locks hold
    assert np.abs(c.torque_sensor_nm).max() > 1.0
    for k, strapped in enumerate(np.asarray(cond.strapped)):
        assert (np.abs(c.tissue_force_n[:, k]).max() > 0.1) == bool(strapped)
    sliders = c.qpos[:, list(sim.idx.slider_qpos)]
    for j, locked in enumerate(np.asarray(cond.lock)[:4]):
        if locked:
            assert np.ptp(sliders[:, j]) < 1e-3


def _trial(sim, m, p, cfg, experiment="III", seconds=0.3, **kw):
    spec, q, qd = fast_reference(sim, experiment, seconds=seconds, elbow_deg=150.0, **kw)
    native.write_native_params(m, p, spec.condition(), cfg, sim.sex)
    z0 = native.initial_state(m, np.asarray(sim.initial_qpos(q[0])))
    return z0, native.controls(q, qd)


def test_plugin_state_carried_by_get_set_state(sim, default_params, sim_config):
    """A rollout split in two (state through mj_getState/mj_setState and mujoco.rollout) equals one."""
    m = native.native_model_for(sim)
    z0, u = _trial(sim, m, default_params, sim_config)
    half = u.shape[0] // 2
    full, sens = native.rollout_batch(m, z0, u[None], nthread=1)
    a, sa = native.rollout_batch(m, z0, u[None, :half], nthread=1)
    b, sb = native.rollout_batch(m, a[0, -1], u[None, half:], nthread=1)
    np.testing.assert_array_equal(np.concatenate([a[0], b[0]]), full[0])
    np.testing.assert_array_equal(np.concatenate([sa[0], sb[0]]), sens[0])

    # the same through mj_step on MjData objects
    sl = native.state_slices(m)
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, z0, native.STATE_SPEC)
    for t in range(half):
        d.ctrl[:] = u[t]
        mujoco.mj_step(m, d)
    mid = np.empty_like(z0)
    mujoco.mj_getState(m, d, mid, native.STATE_SPEC)
    np.testing.assert_array_equal(mid, full[0, half - 1])
    tissue = mid[sl["plugin"]]
    assert tissue.size == m.npluginstate and np.abs(tissue).max() > 1e-5     # the tissue state moved
    d2 = mujoco.MjData(m)
    mujoco.mj_setState(m, d2, mid, native.STATE_SPEC)
    for t in range(half, u.shape[0]):
        d2.ctrl[:] = u[t]
        mujoco.mj_step(m, d2)
    end = np.empty_like(z0)
    mujoco.mj_getState(m, d2, end, native.STATE_SPEC)
    np.testing.assert_array_equal(end, full[0, -1])

    # dropping the tissue state changes the continuation: the state is really used
    lost = mid.copy()
    lost[sl["plugin"]] = 0.0
    c, _ = native.rollout_batch(m, lost, u[None, half:], nthread=1)
    assert np.abs(c[0, -1, sl["qpos"]] - full[0, -1, sl["qpos"]]).max() > 1e-9


def _perturbed(p, k: int):
    """Parameter set k: tissue, slider friction and upper-arm mass scaled differently."""
    s = 1.0 + 0.15 * k
    tis, sl, arm = p.participant.tissue, p.device.sliders, p.participant.arm
    tis = dataclasses.replace(tis, elastic_n_per_m=tis.elastic_n_per_m * s, hysteresis_n_per_m=tis.hysteresis_n_per_m / s)
    sl = dataclasses.replace(sl, coulomb_n=sl.coulomb_n * s)
    arm = dataclasses.replace(arm, upper_arm_mass_kg=arm.upper_arm_mass_kg * s)
    return dataclasses.replace(p, device=dataclasses.replace(p.device, sliders=sl),
                               participant=dataclasses.replace(p.participant, tissue=tis, arm=arm))


def test_rollout_many_models_two_threads(sim, default_params, sim_config):
    """mujoco.rollout over 4 models with different parameters on 2 threads equals serial rollouts;
    and one model shared by 2 threads (4 lanes, different trials) equals its serial rollouts."""
    base = native.native_model_for(sim)
    ms, z0s, us = [], [], []
    for k in range(4):
        m = copy.copy(base)
        z0, u = _trial(sim, m, _perturbed(default_params, k), sim_config)
        ms.append(m), z0s.append(z0), us.append(u)
    par, spar = native.rollout_batch(ms, np.stack(z0s), np.stack(us), nthread=2)
    for k in range(4):
        ser, sser = native.rollout_batch(ms[k], z0s[k], us[k][None], nthread=1)
        np.testing.assert_array_equal(par[k], ser[0])
        np.testing.assert_array_equal(spar[k], sser[0])
    assert rel_dev(par[3], par[0]) > 1e-6          # the parameters made a difference

    shared = copy.copy(base)
    lanes = [_trial(sim, shared, default_params, sim_config, e)[1] for e in ("I", "II", "III", "IV")]
    z0, _ = _trial(sim, shared, default_params, sim_config)
    n = min(u.shape[0] for u in lanes)
    u = np.stack([x[:n] for x in lanes])
    par, spar = native.rollout_batch(shared, np.stack([z0] * 4), u, nthread=2)
    for k in range(4):
        ser, sser = native.rollout_batch(shared, z0, u[k][None], nthread=1)
        np.testing.assert_array_equal(par[k], ser[0])
        np.testing.assert_array_equal(spar[k], sser[0])


def test_writer_changes_rollout_like_a_fresh_model(sim, default_params, sim_config):
    """Writing new parameters into a used model = building a new model with them (no recompile)."""
    p_b = _perturbed(default_params, 3)
    m = native.native_model_for(sim)
    z0, u = _trial(sim, m, default_params, sim_config)
    s_a, _ = native.rollout_batch(m, z0, u[None], nthread=1)
    z0, u = _trial(sim, m, p_b, sim_config)                     # rewrite in place
    s_b, sens_b = native.rollout_batch(m, z0, u[None], nthread=1)
    fresh = native.native_model_for(sim)
    z0f, uf = _trial(sim, fresh, p_b, sim_config)
    s_f, sens_f = native.rollout_batch(fresh, z0f, uf[None], nthread=1)
    np.testing.assert_array_equal(s_b, s_f)
    np.testing.assert_array_equal(sens_b, sens_f)
    assert rel_dev(s_b, s_a) > 1e-6

    # the condition is a parameter too: locking through the writer = the oracle's locked trial
    spec, q, qd = fast_reference(sim, "IV", seconds=0.2, elbow_deg=150.0)
    nat = native_rollout(sim, p_b, spec.condition(), q, qd, sim_config, m)
    assert_traj_close(nat, c_reference.rollout_c(sim, p_b, spec.condition(), q, qd, sim_config))


# ---------------------------------------------------------------------------
# The library: built by the install, registered on import; models/scene_native.xml; coexos-id view

def test_installed_library_matches_this_mujoco_and_source():
    """The install compiled the library beside the package from this coexos_plugin.c for this mujoco,
    and importing coexos_id.physics.native registered it (no compile at run time)."""
    path = library.library_path()
    assert path.parent == build.HERE and path.is_file()
    assert build.build_info(path) == {"mujoco": mujoco.__version__, "source": build.source_sha256()}
    assert library._lib is not None
    spec = mujoco.MjSpec()
    spec.activate_plugin(library.PLUGIN_NAME)      # known to MuJoCo's plugin table


def test_library_errors_say_to_reinstall(tmp_path, monkeypatch):
    with pytest.raises(library.LibraryError, match=r"missing: re-run the install.*pip install -e \."):
        library.check(tmp_path / "libcoexos_physics.so", mujoco.__version__)
    with pytest.raises(library.LibraryError, match=r"built for mujoco .*, this is mujoco 0\.0\.0: re-run"):
        library.check(library.library_path(), "0.0.0")
    edited = tmp_path / "coexos_plugin.c"                   # the source changed after the install
    edited.write_text(build.SOURCE.read_text() + "// edited\n")
    monkeypatch.setattr(build, "SOURCE", edited)
    with pytest.raises(library.LibraryError, match=r"coexos_plugin\.c changed since .* re-run the install"):
        library.check(library.library_path(), mujoco.__version__)


def test_build_compiles_the_plugin_and_explains_a_missing_compiler(tmp_path):
    """The build step the install runs: the library gets its marker; no compiler -> what to install."""
    out = build.compile_library(tmp_path / build.LIBRARY_NAME)
    assert build.build_info(out) == {"mujoco": mujoco.__version__, "source": build.source_sha256()}
    with pytest.raises(build.BuildError) as e:
        build.compile_library(tmp_path / "x.so", cc="no-such-compiler-cc")
    msg = str(e.value)
    assert "\n" not in msg and "needs a C compiler" in msg and "apt-get install gcc" in msg
    assert "no-such-compiler-cc" in msg and not (tmp_path / "x.so").exists()


def test_import_mujoco_alone_registers_the_plugin():
    """What ``python -m mujoco.viewer --mjcf models/scene_native.xml`` relies on: mujoco calls the
    package's ``mujoco.plugins`` entry point at import, which loads the plugin without JAX."""
    code = ("import sys, mujoco; m = mujoco.MjModel.from_xml_path(sys.argv[1]); "
            "print(m.nplugin, 'jax' in sys.modules, 'coexos_id.physics.native.engine' in sys.modules)")
    r = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-c", code, str(scene.SCENE_NATIVE)],
                       capture_output=True, text=True, timeout=120, check=False, env={**os.environ, "PYTHONWARNINGS": ""})
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["1", "False", "False"]


def test_scene_native_xml_is_current():
    """models/scene_native.xml is what the generator makes from the code now."""
    assert scene.SCENE_NATIVE.read_text() == scene.scene_xml(), \
        "models/scene_native.xml is stale: run python -m coexos_id.physics.native.scene"


def test_scene_native_xml_runs_the_full_physics(sim, default_params, sim_config):
    """MuJoCo loads the MJCF by itself and steps 1 s of Experiment I: the exo elevates the arm through
    the tissue (cuff and strap stay together, the arm's elbow follows the exo's), as the engine does."""
    m = mujoco.MjModel.from_xml_path(str(scene.SCENE_NATIVE))
    spec, q, qd = fast_reference(sim, "I", seconds=1.0)
    z0 = native.initial_state(m, np.asarray(sim.initial_qpos(q[0])))
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, z0, native.STATE_SPEC)
    cuff, strap = (m.site(n).id for n in names.CUFF_SITES[0])
    exo_elbow, arm_elbow = m.body(names.R4_LINK).id, m.body(names.FOREARM).id
    u = native.controls(q, qd)
    gap, elbow_gap, strap_z, force = [], [], [], []
    for k in range(u.shape[0]):
        d.ctrl[:] = u[k]
        mujoco.mj_step(m, d)
        gap.append(np.linalg.norm(d.site_xpos[cuff] - d.site_xpos[strap]))
        elbow_gap.append(np.linalg.norm(d.xpos[exo_elbow] - d.xpos[arm_elbow]))
        strap_z.append(d.site_xpos[strap][2])
        force.append(d.sensordata[5:11].copy())
    force = np.array(force)
    assert all(w.number == 0 for w in d.warning)
    assert np.isfinite(force).all() and np.abs(force[:, :3]).max() > 1.0 and np.abs(force[:, 3:]).max() == 0.0
    assert max(gap) < 0.04 and max(elbow_gap) < 0.05          # carried: within a few cm of the exo
    assert strap_z[-1] - strap_z[0] > 0.05                    # and really lifted (phi 0 -> 45 deg)
    # the same physics as the engine's rollout (to the MJCF's printed precision)
    states, sens = native.rollout_batch(m, z0, u[None], nthread=1)
    nat = native_rollout(sim, default_params, spec.condition(), q, qd, sim_config, native.native_model_for(sim))
    xml = native.trajectory_from(m, z0, states[0], sens[0], q, sim.substeps)
    assert_traj_close(xml, nat, rel=1e-5)


def _view(capsys, *argv):
    rc = cli.main(["view", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_view_headless_plays_the_trial(capsys, tmp_path):
    rc, out, _ = _view(capsys, "--experiment", "III", "--headless", "0.5")
    assert rc == 0 and len(out.splitlines()) == 1
    assert "Experiment III" in out and "simulated 0.500 s in 500 steps" in out
    ua, fa = (float(x) for x in out.split("max tissue force ")[1].replace(" N (upper arm),", "").split()[:2])
    assert 0.0 < ua < 1e3 and 0.0 < fa < 1e3                    # both cuffs strapped in III
    pfile = tmp_path / "p.json"
    assert cli.main(["params", "--defaults", str(pfile)]) == 0
    capsys.readouterr()
    rc, out, _ = _view(capsys, "--params", str(pfile), "--experiment", "I", "--side", "left", "--headless", "0.2")
    assert rc == 0 and "left arm" in out and "in 200 steps" in out and "0.00 N (forearm)" in out


@pytest.mark.parametrize("argv, msg", [
    (["--params", "no/such.json", "--headless", "1"], "no/such.json: no such parameter file"),
    (["--experiment", "V", "--headless", "1"], "unknown experiment 'V'"),
    (["--released", "--headless", "1"], "--released applies to Experiment IV only"),
    (["--headless", "-1"], "SECONDS must be in"),
])
def test_view_bad_input_is_one_line(capsys, argv, msg):
    rc, out, err = _view(capsys, *argv)
    assert rc == 2 and out == ""
    assert len(err.splitlines()) == 1 and err.startswith("coexos-id view: error: ") and msg in err


def test_view_window_loop_keeps_to_real_time(monkeypatch, default_params):
    """The window's loop (a stand-in for mujoco.viewer.launch_passive, a simulated clock): it steps the
    trial under the viewer's lock, syncs every frame, and keeps simulated time within one frame and one
    step behind the clock, never ahead of it."""
    import mujoco.viewer

    from coexos_id.cli import view
    from coexos_id.experiments import protocol

    class Clock:
        t = 100.0

        def __call__(self):
            return self.t

        def sleep(self, s):
            self.t += s

    clock, frames = Clock(), 30
    lag = []

    class FakeViewer:
        def __init__(self, m, d):
            self.d, self.frames, self.start = d, 0, clock()

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def is_running(self):
            return self.frames < frames

        def lock(self):
            return contextlib.nullcontext()

        def sync(self):
            self.frames += 1
            lag.append((clock() - self.start) - player.steps * player.dt)

    made = []
    monkeypatch.setattr(mujoco.viewer, "launch_passive", lambda m, d: made.append(FakeViewer(m, d)) or made[-1])
    player = view.Player(protocol.experiment("III", speed_deg_s=60.0, settle_s=0.05), default_params)
    line = player.run_viewer(clock=clock, sleep=clock.sleep)
    assert made[0].frames == frames and made[0].d is player.d
    assert all(-1e-12 <= x <= view.FRAME_S + player.dt for x in lag), lag
    assert abs(player.steps * player.dt - (frames - 1) * view.FRAME_S) <= player.dt   # the clock's time, stepped
    assert np.isfinite(player.d.qpos).all()
    assert line.startswith(f"simulated {player.steps * player.dt:.3f} s in {player.steps} steps")


def test_plugin_refuses_models_it_cannot_step():
    """The implicit slope lives on d->M's diagonal, which only Euler's damping solve reads: the plugin
    refuses (a Python exception, not a wrong result) another integrator, Euler's damping disabled after
    the data were made, and a layout whose ids do not fit the model."""
    m = native.native_model("right")
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    with pytest.raises(mujoco.FatalError, match="Euler integrator"):
        mujoco.MjData(m)

    m = native.native_model("right")
    d = mujoco.MjData(m)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    with pytest.raises(mujoco.FatalError, match="implicit damping"):
        mujoco.mj_step(m, d)

    m = native.native_model("right")
    adr = m.numeric_adr[m.numeric(native.LAYOUT_FIELD).id] + native.model_layout()["QREF_ACTUATORS"].start
    m.numeric_data[adr] = m.nu + 3
    with pytest.raises(mujoco.FatalError, match="actuator id of coexos_layout is out of range"):
        mujoco.MjData(m)
