"""Native lanes in batches of bounded memory (``physics.backend.LANE_BATCH_BYTES``)."""

import dataclasses

import numpy as np
from conftest import fast_reference

from coexos_id.physics import backend

FIELDS = ("qpos", "qvel", "torque_sensor_nm", "tissue_force_n")


def test_lanes_in_memory_bounded_batches_equal_one_batch(sim, default_params, sim_config, monkeypatch):
    """``backend.rollout_lanes`` split into batches of at most one or two lanes' memory (the budget that
    keeps a cohort Jacobian in memory) gives the trajectories of one batch, bit for bit, in lane order."""
    spec, q, qd = fast_reference(sim, "III", seconds=0.3, elbow_deg=150.0)
    tis = default_params.participant.tissue
    ps = [dataclasses.replace(default_params, participant=dataclasses.replace(
        default_params.participant, tissue=dataclasses.replace(tis, elastic_n_per_m=tis.elastic_n_per_m * (1 + 0.3 * k))))
        for k in range(5)]
    conds = [spec.condition()] * 5
    whole = backend.rollout_lanes(sim, ps, conds, [q] * 5, [qd] * 5, sim_config)
    one = backend.lane_bytes(backend.pool_for(sim).template, q.shape[0] // sim.substeps * sim.substeps)
    assert backend.lane_batches([one] * 5, budget=2 * one) == [[0, 1], [2, 3], [4]]
    assert backend.lane_batches([3 * one, one], budget=2 * one) == [[0], [1]]
    for budget in (one, 2 * one):
        monkeypatch.setattr(backend, "LANE_BATCH_BYTES", budget)
        split = backend.rollout_lanes(sim, ps, conds, [q] * 5, [qd] * 5, sim_config)
        for a, b in zip(split, whole):
            for f in FIELDS:
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert np.abs(whole[4].qpos - whole[0].qpos).max() > 1e-9     # the lanes differ: the order is checked
