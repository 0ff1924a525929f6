"""Parameter sets: pytree behaviour, flat names and units, files and their errors."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coexos_id.model import paramfile, params, units


def test_flat_names_are_unique_and_carry_units(default_params):
    names = params.flat_names(default_params)
    assert len(names) == len(set(names))
    assert "sliders.P3.stiffness_n_per_m" in names and units.unit_of("sliders.P3.stiffness_n_per_m") == "N/m"
    assert units.unit_of("drives.R2.viscous_nm_s_per_rad") == "N*m*s/rad"
    assert units.unit_of("tissue.upper_arm.hysteresis_500um_n_per_m") == "N/m"
    assert all(units.unit_of(n) for n in names)


def test_flat_roundtrip(default_params):
    flat = params.to_flat(default_params)
    flat["sliders.P3.stiffness_n_per_m"] = 321.0
    p = params.from_flat(flat)
    assert float(p.device.sliders.stiffness_n_per_m[2]) == 321.0
    assert params.to_flat(p) == flat


def test_params_are_vmappable_pytrees(default_params):
    batch = jax.tree.map(lambda x: jnp.stack([x, 2 * x]), default_params)
    total = jax.vmap(lambda p: jnp.sum(p.device.sliders.stiffness_n_per_m))(batch)
    s = float(np.sum(default_params.device.sliders.stiffness_n_per_m))
    np.testing.assert_allclose(total, [s, 2 * s])


def test_save_load_roundtrip(tmp_path, default_params):
    f = paramfile.save(default_params, tmp_path / "p.json")
    p = paramfile.load(f)
    assert params.to_flat(p) == pytest.approx(params.to_flat(default_params))
    with pytest.raises(FileExistsError):
        paramfile.save(default_params, f)


def _write(tmp_path, mutate):
    flat = params.to_flat(params.default_params())
    doc = {"parameters": {n: {"value": v, "unit": units.unit_of(n)} for n, v in flat.items()}}
    mutate(doc["parameters"])
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(doc))
    return f


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("sliders.P3.stiffness_n_per_m"), "missing parameter.*sliders.P3.stiffness_n_per_m"),
    (lambda d: d.update({"sliders.P5.stiffness_n_per_m": {"value": 1.0, "unit": "N/m"}}),
     "unknown parameter 'sliders.P5.stiffness_n_per_m'"),
    (lambda d: d.update({"sliders.P3.stiffness_n_per_m": {"value": 0.15, "unit": "N/mm"}}),
     r"sliders.P3.stiffness_n_per_m: unit 'N/mm' given, expected 'N/m' \(multiply by 1000"),
    (lambda d: d.update({"sliders.P3.stiffness_n_per_m": {"value": -5.0, "unit": "N/m"}}),
     "sliders.P3.stiffness_n_per_m = -5 N/m is outside the physical range"),
    (lambda d: d.update({"shoulder.l0_m": {"value": 180.0, "unit": "m"}}), "shoulder.l0_m = 180 m is outside"),
    (lambda d: d.update({"drives.R1.coulomb_nm": {"value": "1.2", "unit": "N*m"}}),
     "drives.R1.coulomb_nm: value '1.2' is not a number"),
    (lambda d: d.update({"drives.R1.coulomb_nm": 1.2}), "drives.R1.coulomb_nm: expected"),
])
def test_bad_files_name_the_problem(tmp_path, mutate, message):
    f = _write(tmp_path, mutate)
    with pytest.raises(params.ParameterError, match=message) as e:
        paramfile.load(f)
    assert str(f) in str(e.value)


def test_every_problem_is_reported_at_once(tmp_path):
    def mutate(d):
        d["sliders.P1.coulomb_n"]["value"] = -1.0
        d["sliders.P2.coulomb_n"]["unit"] = "kg"
    with pytest.raises(params.ParameterError) as e:
        paramfile.load(_write(tmp_path, mutate))
    assert "sliders.P2.coulomb_n: unit 'kg'" in str(e.value)


def test_not_json_and_missing_file(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text("{not json")
    with pytest.raises(params.ParameterError, match="not valid JSON"):
        paramfile.load(bad)
    with pytest.raises(params.ParameterError, match="no such parameter file"):
        paramfile.load(tmp_path / "absent.json")


def test_nan_is_impossible(default_params):
    flat = params.to_flat(default_params)
    flat["tissue.forearm.elastic_n_per_m"] = float("nan")
    with pytest.raises(params.ParameterError, match="tissue.forearm.elastic_n_per_m = nan is not a finite number"):
        params.check(params.from_flat(flat))


def test_identified_names_exclude_measured_quantities():
    ident = params.identified_names()
    assert "sliders.P3.stiffness_n_per_m" in ident and "shoulder.l0_m" in ident
    assert not any(n.startswith(("arm.", "geometry.")) or n.endswith("armature_kg_m2") for n in ident)
