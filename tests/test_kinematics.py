"""Paper Eqs. 5-8 (coexos_id.model.kinematics) and `coexos-id kinematics`."""

import subprocess
import sys

import numpy as np
import pytest

from coexos_id.model import kinematics as k


def test_eq5_reference_values():
    # Issue check: l0 = 180 mm, phi = 120 deg -> (120.2, -23.4, 77.7) mm; phi = 0 -> (180, 0, 0).
    x, y, z = (float(v) for v in k.gh_centre_mm(120.0, 180.0))
    assert x == pytest.approx(120.2, abs=0.05)
    assert y == pytest.approx(-23.4, abs=0.05)
    assert z == pytest.approx(77.7, abs=0.05)
    assert [float(v) for v in k.gh_centre_mm(0.0, 180.0)] == pytest.approx([180.0, 0.0, 0.0], abs=1e-9)


def test_eq5_piecewise_branches_are_continuous():
    for edge in (0.0, 30.0, 70.0):
        lo = np.array(k.gh_centre_mm(edge - 1e-6))
        hi = np.array(k.gh_centre_mm(edge + 1e-6))
        np.testing.assert_allclose(lo, hi, atol=1e-4)


def test_eq6_passive_sliders_follow_gh():
    phi = np.linspace(0, 120, 13)
    x0, y0, _ = k.gh_centre_mm(phi)
    d1, d2 = k.passive_d12_mm(phi)
    np.testing.assert_allclose(d1, np.asarray(x0) - 180.0, atol=1e-4)    # displacement from phi0 = 0
    np.testing.assert_allclose(d2, y0, atol=1e-4)
    assert float(d1[-1]) == pytest.approx(-59.8, abs=0.1)                 # medial: beyond P1's +-50 mm range


def test_eq8_readings_give_the_documented_maxima():
    phi = np.arange(0.0, 120.5, 0.5)
    corrected = np.asarray(k.passive_d3_mm(phi))
    literal = np.asarray(k.passive_d3_mm(phi, reading=k.READING_LITERAL))
    # Documented in the module docstring and the README beside the paper's 106 mm.
    assert corrected.max() == pytest.approx(116.4, abs=0.1)
    assert phi[corrected.argmax()] == 120.0
    assert np.all(np.diff(corrected[phi >= 45.0]) >= 0), "sign-corrected d3 rises monotonically over 45-120 deg"
    assert literal.max() == pytest.approx(35.3, abs=0.1)
    assert float(literal[-1]) == pytest.approx(12.0, abs=0.1)
    assert float(k.passive_d3_mm(0.0)) == 0.0


def test_eq7_reduces_to_collinear_links_at_zero():
    # At phi = 0 the links are collinear: l3 = l1 + l2.
    assert float(k.l3_mm(0.0)) == pytest.approx(k.D0_MM + k.L2_MM)


def test_unknown_reading_is_refused():
    with pytest.raises(ValueError, match="reading"):
        k.passive_d3_mm(10.0, reading="typo")


def test_si_wrapper_matches_mm_equations():
    phi = np.radians(np.array([0.0, 50.0, 120.0]))
    d = np.asarray(k.gh_displacement_m(phi, 0.18))
    x, y, z = k.gh_centre_mm(np.degrees(phi), 180.0)
    np.testing.assert_allclose(d, np.stack([np.asarray(x) - 180.0, y, z], axis=-1) * 1e-3, atol=1e-12)


def test_cli_prints_csv():
    out = subprocess.run([sys.executable, "-m", "coexos_id.cli", "kinematics", "--phi", "0:120:60", "--l0", "180"],
                         capture_output=True, text=True, check=True).stdout.strip().splitlines()
    assert out[0] == "phi_deg,x0_mm,y0_mm,z0_mm,d1_mm,d2_mm,d3_mm"
    rows = np.array([[float(v) for v in line.split(",")] for line in out[1:]])
    assert rows[:, 0].tolist() == [0.0, 60.0, 120.0]
    assert rows[2, 1:4] == pytest.approx([120.1848, -23.3616, 77.6992], abs=1e-3)
    assert rows[0, 4:7] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)       # d1-d3 are displacements from phi0


def test_cli_rejects_bad_range():
    r = subprocess.run([sys.executable, "-m", "coexos_id.cli", "kinematics", "--phi", "0:120"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "START:STOP:STEP" in r.stderr


@pytest.mark.parametrize("args, words", [
    (["--phi", "0:1e5:1"], "100001 angles"),            # was a traceback
    (["--d0", "-1000"], "--d0: -1000 is outside"),      # printed NaN rows with exit 0
    (["--l0", "0"], "--l0: 0 is outside"), (["--l0", "-180"], "--l0: -180 is outside"),
    (["--phi", "0:400:100"], "phi = 200 deg is outside"), (["--phi0", "1e9"], "--phi0: 1e9 is outside"),
    (["--l2", "20"], "cannot close"), (["--phi", "nan:1:1"], "finite"), (["--l0", "nan"], "not a finite number"),
])
def test_cli_refuses_impossible_inputs_in_one_line(args, words, capsys):
    from coexos_id.cli import main as cli
    try:
        rc = cli.main(["kinematics", *args])
    except SystemExit as e:                       # a usage error (argparse)
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_cli_accepts_negative_ranges_without_an_equals_sign(capsys):
    from coexos_id.cli import main as cli
    assert cli.main(["kinematics", "--phi", "-50:0:25"]) == 0
    rows = capsys.readouterr().out.strip().splitlines()[1:]
    assert [float(r.split(",")[0]) for r in rows] == [-50.0, -25.0, 0.0]


def test_table_refuses_inputs_where_the_mechanism_cannot_close():
    with pytest.raises(ValueError, match="cannot close"):
        k.kinematics_table(np.array([0.0, 90.0]), d0_mm=300.0)
    with pytest.raises(ValueError, match="l0 = 0 mm is outside"):
        k.kinematics_table(np.array([0.0]), l0_mm=0.0)
