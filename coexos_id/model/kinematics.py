"""Paper kinematics: GH centre and passive-joint displacements (Zhang et al. 2018, Eqs. 5-8).

All functions are pure array maths and accept scalars or arrays: ``jax.numpy`` by default, or
the array namespace ``xp`` given (``numpy`` for the controller, which imports no JAX; this module
imports JAX only when a function is called without ``xp``).  Angles in degrees and lengths in
millimetres here only, because that is how the paper states the regressions.  Everything else in
the package is SI.

Readings of the printed equations
---------------------------------
* Eq. 5, ``l_SG``: printed as ``(-1.6e-5 phi + 3e-4 phi + 1) l0``.  Two linear
  terms in ``phi`` would have been written as one; the source regression
  (Klopcar & Lenarcic 2006) is quadratic, ``(-1.6e-5 phi^2 + 3e-4 phi + 1) l0``.
  We implement the quadratic.  Check: at ``phi = 120 deg`` with ``l0 = 180 mm``
  it gives ``z0 = 77.7 mm``, which matches the paper's Fig. 9.
* Eq. 6 equates P1/P2's displacement with the GH position (``d1 = x0``, 180 mm
  at rest); we return the displacement from ``phi0``, ``d1 = x0(phi) - x0(phi0)``,
  which is what the sliders' draw-wire sensors read.
* Eqs. 7-8: ``l3 = l1 cos(phi) + sqrt(l2^2 - l1^2 sin^2(phi))``, ``d3 = l3(phi0) -
  l3(phi)`` with ``l1 = d0 - z0``.  Taken literally (``READING_LITERAL``) this
  gives a d3 that rises to 35.3 mm at 77 deg and falls back to 12.0 mm at
  120 deg (phi0 = 0) -- not the "nearly linear" curve with a 106 mm maximum the
  paper reports.  Flipping the sign of z0 in the ground link, ``l1 = d0 + z0``
  (``READING_SIGN_CORRECTED``, the default), gives a nearly linear d3, monotonic
  over the tested 45-120 deg (a 1.5 mm dip at 30-43 deg, where z0 starts to
  grow), that reaches 116.4 mm at 120 deg (115.7 mm from phi0 = 45 deg): the only
  reading we found with the reported shape, 10 % above the printed 106 mm.
  Neither reading is used by the simulation, whose passive displacements come
  from the MJCF geometry and the dynamics; the paper's *measured* figures
  (95 mm maximum, hysteresis) remain the targets of the calibrated model.
"""

from __future__ import annotations

L0_MM = 180.0     # mean initial |SG| of the paper's 20 participants (§3.1)
D0_MM = 30.0      # Table 4: R2 placed d0 above the GH at phi = 0
L2_MM = 150.0     # Table 4: GH centre to the passive rotation on the upper arm
PHI0_DEG = 0.0    # initial elevation angle of Eq. 8 (Fig. 11 starts at 0 deg)

READING_LITERAL = "literal"
READING_SIGN_CORRECTED = "sign-corrected"
READINGS = (READING_LITERAL, READING_SIGN_CORRECTED)


def _namespace(xp):
    """``xp``, or ``jax.numpy`` when none is given."""
    if xp is None:
        import jax.numpy as jnp
        return jnp
    return xp


def l_sg_mm(phi_deg, l0_mm=L0_MM, xp=None):
    """Length of the vector SG [mm] (Eq. 5, quadratic reading)."""
    phi = _namespace(xp).asarray(phi_deg)
    return (-1.6e-5 * phi**2 + 3e-4 * phi + 1.0) * l0_mm


def elevation_inclination_deg(phi_deg, xp=None):
    """phi_ed: elevation/depression inclination of SG [deg] (Eq. 5)."""
    xp = _namespace(xp)
    phi = xp.asarray(phi_deg)
    return xp.where(phi < 0.0, -0.3 * phi, xp.where(phi <= 30.0, 0.0, 0.36 * phi - 10.8))


def protraction_inclination_deg(phi_deg, xp=None):
    """phi_pr: protraction/retraction inclination of SG [deg] (Eq. 5)."""
    xp = _namespace(xp)
    phi = xp.asarray(phi_deg)
    return xp.where(phi < 0.0, 0.35 * phi, xp.where(phi <= 70.0, 0.0, -0.22 * phi + 15.4))


def gh_centre_mm(phi_deg, l0_mm=L0_MM, xp=None):
    """GH centre (x0, y0, z0) [mm] in the thorax frame {0} (Eq. 5).

    x0 lateral, y0 anterior, z0 up; origin on the midline.  Returns a tuple of
    arrays shaped like ``phi_deg``.
    """
    xp = _namespace(xp)
    l_sg = l_sg_mm(phi_deg, l0_mm, xp)
    ed = xp.radians(elevation_inclination_deg(phi_deg, xp))
    pr = xp.radians(protraction_inclination_deg(phi_deg, xp))
    return (l_sg * xp.cos(ed) * xp.cos(pr),
            l_sg * xp.cos(ed) * xp.sin(pr),
            l_sg * xp.sin(ed))


def gh_displacement_m(phi_rad, l0_m, xp=None):
    """GH displacement from its phi = 0 position [m], SI wrapper used by the physics and the controller.

    ``phi_rad``: humeral elevation [rad]; returns an array (..., 3).
    """
    xp = _namespace(xp)
    x, y, z = gh_centre_mm(xp.degrees(phi_rad), l0_m * 1e3, xp)
    return xp.stack([x * 1e-3 - l0_m, y * 1e-3, z * 1e-3], axis=-1)


def passive_d12_mm(phi_deg, l0_mm=L0_MM, phi0_deg=PHI0_DEG):
    """Displacements d1, d2 of P1 and P2 [mm] (Eq. 6).

    Eq. 6 prints ``d1 = x0, d2 = y0``, equating a slider's displacement with the
    GH's position (x0 = 180 mm at rest).  We return the displacement from the
    initial angle, ``d1 = x0(phi) - x0(phi0)``, like Eq. 8 does for d3, so that
    d1 is what P1's draw-wire sensor reads (0 at the strapping pose).
    """
    x0, y0, _ = gh_centre_mm(phi_deg, l0_mm)
    x00, y00, _ = gh_centre_mm(phi0_deg, l0_mm)
    return x0 - x00, y0 - y00


def ground_link_mm(phi_deg, l0_mm=L0_MM, d0_mm=D0_MM, reading=READING_SIGN_CORRECTED):
    """l1 = |o2 o_g| of the guide-bar mechanism [mm] (Eq. 7), for the chosen reading."""
    _, _, z0 = gh_centre_mm(phi_deg, l0_mm)
    if reading == READING_LITERAL:
        return d0_mm - z0
    if reading == READING_SIGN_CORRECTED:
        return d0_mm + z0
    raise ValueError(f"unknown reading {reading!r} of Eq. 7; use one of {READINGS}")


def l3_mm(phi_deg, l0_mm=L0_MM, d0_mm=D0_MM, l2_mm=L2_MM, reading=READING_SIGN_CORRECTED):
    """l3 = |o2 o_R| [mm] (Eq. 7)."""
    xp = _namespace(None)
    l1 = ground_link_mm(phi_deg, l0_mm, d0_mm, reading)
    phi = xp.radians(xp.asarray(phi_deg))
    return l1 * xp.cos(phi) + xp.sqrt(l2_mm**2 - (l1 * xp.sin(phi)) ** 2)


def passive_d3_mm(phi_deg, l0_mm=L0_MM, d0_mm=D0_MM, l2_mm=L2_MM, phi0_deg=PHI0_DEG,
                  reading=READING_SIGN_CORRECTED):
    """Displacement d3 of P3 [mm] (Eq. 8: d3 = l3(phi0) - l3(phi))."""
    return (l3_mm(phi0_deg, l0_mm, d0_mm, l2_mm, reading)
            - l3_mm(phi_deg, l0_mm, d0_mm, l2_mm, reading))


# The inputs the table accepts: the humeral elevation's range and lengths of a human shoulder and
# of the mechanism (Eq. 5 is a regression over elevations of 0-180 deg; beyond these it means nothing).
PHI_RANGE_DEG = (-90.0, 180.0)
L0_RANGE_MM = (50.0, 400.0)           # |SG| at phi = 0 (paper: 180 mm)
D0_RANGE_MM = (-300.0, 300.0)         # R2 above the GH (paper: 30 mm)
L2_RANGE_MM = (10.0, 1000.0)          # GH to the upper-arm rotation (paper: 150 mm)


def check_table_inputs(phi_deg, l0_mm, d0_mm, l2_mm, phi0_deg) -> None:
    """Refuse inputs outside the ranges above (ValueError naming the input, its value and its range)."""
    import numpy as np
    phi = np.atleast_1d(np.asarray(phi_deg, dtype=float))
    if phi.size == 0:
        raise ValueError("phi: no angles given")
    checks = (("phi", phi, PHI_RANGE_DEG, "deg"), ("phi0", np.asarray([phi0_deg], float), PHI_RANGE_DEG, "deg"),
              ("l0", np.asarray([l0_mm], float), L0_RANGE_MM, "mm"),
              ("d0", np.asarray([d0_mm], float), D0_RANGE_MM, "mm"),
              ("l2", np.asarray([l2_mm], float), L2_RANGE_MM, "mm"))
    for name, v, (lo, hi), unit in checks:
        bad = v[~(np.isfinite(v) & (v >= lo) & (v <= hi))]
        if bad.size:
            raise ValueError(f"{name} = {bad[0]:g} {unit} is outside {lo:g}..{hi:g} {unit}")


def kinematics_table(phi_deg, l0_mm=L0_MM, d0_mm=D0_MM, l2_mm=L2_MM, phi0_deg=PHI0_DEG,
                     reading=READING_SIGN_CORRECTED):
    """Columns of ``coexos-id kinematics``: dict name -> array [deg or mm].

    ValueError (naming the input) for inputs outside the ranges above, or where the guide-bar
    mechanism of Eq. 7 cannot close (``|l1 sin(phi)| > l2``: d3 would be NaN)."""
    import numpy as np
    check_table_inputs(phi_deg, l0_mm, d0_mm, l2_mm, phi0_deg)
    phi = _namespace(None).asarray(phi_deg, dtype=float)
    x0, y0, z0 = gh_centre_mm(phi, l0_mm)
    d1, d2 = passive_d12_mm(phi, l0_mm, phi0_deg)
    d3 = passive_d3_mm(phi, l0_mm, d0_mm, l2_mm, phi0_deg, reading)
    open_at = np.atleast_1d(np.asarray(phi))[~np.isfinite(np.atleast_1d(np.asarray(d3)))]
    if open_at.size:
        raise ValueError(f"the guide-bar mechanism of Eq. 7 cannot close at phi = {open_at[0]:g} deg with d0 = "
                         f"{d0_mm:g} mm, l2 = {l2_mm:g} mm (|l1 sin(phi)| > l2); use a longer l2 or a d0 nearer "
                         f"{D0_MM:g} mm")
    return {"phi_deg": phi, "x0_mm": x0, "y0_mm": y0, "z0_mm": z0,
            "d1_mm": d1, "d2_mm": d2, "d3_mm": d3}
