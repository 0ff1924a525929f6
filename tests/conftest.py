"""Test-session settings: float64, persistent compile cache, shared compiled programs.

MJX programs take tens of seconds to compile on a CI core, so every compiled
function the tests need is built once here (session fixtures) and shared;
the persistent cache (``.jax_cache`` at the repository root) makes reruns cheap.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("COEXOS_JAX_CACHE", str(ROOT / ".jax_cache"))

from coexos_id import jaxsetup  # noqa: E402

jaxsetup.configure(x64=True)
# Strict rank promotion cannot be global: MJX itself broadcasts implicitly.
# Our own maths is checked under it in test_physics.py.

from coexos_id.experiments import protocol  # noqa: E402
from coexos_id.model import params as params_lib  # noqa: E402
from coexos_id.physics import forces as physics  # noqa: E402
from coexos_id.physics.sim import Simulator  # noqa: E402

SUBSTEPS = 5


@pytest.fixture(scope="session")
def sim() -> Simulator:
    return Simulator("right", "male", substeps=SUBSTEPS)


@pytest.fixture(scope="session")
def fit_sim() -> Simulator:
    """The fit's simulator: its default 1 ms step, 10 steps per sample (FitConfig)."""
    return Simulator(substeps=10, timestep=0.001)


@pytest.fixture(scope="session")
def default_params():
    return params_lib.default_params()


@pytest.fixture(scope="session")
def sim_config():
    return physics.default_sim_config()


def fast_reference(sim: Simulator, experiment: str = "III", seconds: float = 2.0, **kw):
    """A quick version of a paper trial: fast elevation, short holds, cut to ``seconds``."""
    kw = {"speed_deg_s": 60.0, "settle_s": 0.1, "hold_s": 0.2, **kw}
    spec = protocol.experiment(experiment, **kw)
    q, qd, _ = protocol.reference(spec, sim.dt)
    n = int(round(seconds / sim.dt)) // sim.substeps * sim.substeps
    return spec, q[:n], qd[:n]


@pytest.fixture(scope="session")
def cohort_2020(tmp_path_factory) -> Path:
    """Seed 2020's cohort (3 participants, the short protocol, the native engine), made as
    ``benchmarks/cohort_fit`` made it for its checkpoints: the dataset folder."""
    from coexos_id.cli import main as cli
    out = tmp_path_factory.mktemp("c2020")
    assert cli.main(["simulate-cohort", "--participants", "3", "--seed", "2020", "--protocol", "short",
                     "--backend", "native", "--out", str(out)]) == 0
    return out / "dataset"


def cohort_trial(dataset: Path, trial_id: str) -> list:
    """The one trial ``trial_id`` of ``dataset`` as the fit reads it (a list of one ``RawTrial``)."""
    from coexos_id.data import datasets
    from coexos_id.identify import problem
    trials = [t for t in problem.raw_trials_from_dataset(datasets.load(dataset)) if t.trial_id == trial_id]
    assert len(trials) == 1, trial_id
    return trials

