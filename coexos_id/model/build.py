"""Building the MuJoCo / MJX model and writing parameters into it.

Layers: the MJCF files (``models/``) -> :func:`load_spec` (MjSpec, mirrored
for a left arm) -> :func:`compile_model` (``mujoco.MjModel``, checked for
features MJX would ignore) -> :func:`put_model` (``mjx.Model``).

Parameters reach a model through :func:`field_updates`, the single list of
"which model field takes which value"; :func:`apply` writes it into an
``mjx.Model`` (the one function that does so, pure and vmappable),
:func:`apply_numpy` into a C ``MjModel`` and :func:`export_mjcf` into an
MjSpec for the fitted MJCF.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from coexos_id.model import names
from coexos_id.model.anthropometry import DE_LEVA_1996
from coexos_id.model.params import Params

MODELS_DIR = Path(__file__).resolve().parents[2] / "models"
SCENE_XML = MODELS_DIR / "scene.xml"


class ModelError(ValueError):
    """The MJCF uses a feature the differentiable simulation cannot honour."""


# ---------------------------------------------------------------------------
# MJCF -> MjSpec -> MjModel

def load_spec(side: str = "right", path: Path | str = SCENE_XML) -> mujoco.MjSpec:
    """The scene as an editable MjSpec; ``side="left"`` mirrors it about the sagittal plane."""
    if side not in names.SIDES:
        raise ValueError(f"side must be one of {names.SIDES}, got {side!r}")
    spec = mujoco.MjSpec.from_file(str(path))
    if side == "left":
        mirror_spec(spec)
    return spec


def mirror_spec(spec: mujoco.MjSpec) -> None:
    """Mirror a model in place about the world's y-z plane (x -> -x).

    Points (positions, ``fromto``) and slide axes are polar vectors: x flips.
    Hinge and ball axes are axial vectors: they become ``(ax, -ay, -az)``, which
    keeps every joint angle's sign meaning (elevation stays elevation).
    The scene's frames are all unrotated; a rotated one is refused rather than
    mirrored wrongly.
    """
    flip = np.array([-1.0, 1.0, 1.0])
    for obj in list(spec.bodies) + list(spec.sites) + list(spec.geoms):
        if not np.allclose(obj.quat, [1, 0, 0, 0]):
            raise ModelError(f"cannot mirror {obj.name!r}: rotated frames are not supported")
    for body in spec.bodies:
        body.pos = body.pos * flip
        body.ipos = body.ipos * flip
    for site in spec.sites:
        site.pos = site.pos * flip
    for geom in spec.geoms:
        geom.pos = geom.pos * flip
        if not np.isnan(geom.fromto[0]):
            geom.fromto = geom.fromto * np.concatenate([flip, flip])
    for joint in spec.joints:
        joint.pos = joint.pos * flip
        if joint.type == mujoco.mjtJoint.mjJNT_SLIDE:
            joint.axis = joint.axis * flip
        else:
            joint.axis = joint.axis * -flip


def check_mjx_supported(m: mujoco.MjModel) -> None:
    """Raise :class:`ModelError` for any model feature that MJX ignores or that needs the solver.

    MJX silently drops some MJCF features (e.g. polynomial joint stiffness) and
    anything that creates constraints makes reverse-mode AD fail; the physics
    that would need them is written as explicit forces instead.
    """
    problems = []
    if m.neq:
        problems.append(f"{m.neq} equality constraint(s)")
    if m.jnt_limited.any():
        problems.append("joint limits on " + ", ".join(m.joint(i).name for i in np.flatnonzero(m.jnt_limited)))
    if m.dof_frictionloss.any():
        problems.append("frictionloss on " + ", ".join(
            m.joint(int(m.dof_jntid[i])).name for i in np.flatnonzero(m.dof_frictionloss)))
    if not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT and (m.geom_contype.any() or m.geom_conaffinity.any()):
        problems.append("contacts are enabled")
    if m.jnt_stiffness.any():
        problems.append("MJCF joint stiffness (write springs as explicit forces in coexos_id/physics/forces.py)")
    stiffpoly = getattr(m, "jnt_stiffnesspoly", None)
    if stiffpoly is not None and np.any(stiffpoly):
        problems.append("polynomial joint stiffness (MJX ignores it)")
    if m.ntendon or m.nflex or m.nu:
        problems.append("tendons, flexes or actuators (drives are explicit torques)")
    if m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
        problems.append("an integrator other than Euler")
    if problems:
        raise ModelError("model uses features the MJX simulation would not honour: " + "; ".join(problems))


def compile_model(spec: mujoco.MjSpec) -> mujoco.MjModel:
    m = spec.compile()
    check_mjx_supported(m)
    return m


@functools.lru_cache(maxsize=4)
def base_model(side: str = "right") -> mujoco.MjModel:
    """Compiled scene (cached; treat as read-only, copy before editing)."""
    return compile_model(load_spec(side))


def put_model(m: mujoco.MjModel) -> mjx.Model:
    return mjx.put_model(m)


# ---------------------------------------------------------------------------
# Indices used by the physics, resolved once from names.

@dataclasses.dataclass(frozen=True)
class Indices:
    """Static addresses into qpos/qvel and site/body arrays (Python ints / tuples)."""
    nq: int
    nv: int
    active_qpos: tuple[int, ...]
    active_dof: tuple[int, ...]
    slider_qpos: tuple[int, ...]
    slider_dof: tuple[int, ...]
    passive_qpos: tuple[int, ...]     # sliders + cuff rotations (lockable)
    passive_dof: tuple[int, ...]
    gh_qpos: tuple[int, ...]
    gh_dof: tuple[int, ...]
    shoulder_qpos: int                # quaternion start
    elbow_qpos: int
    pronation_qpos: int
    humerus_body: int
    cuff_sites: tuple[tuple[int, int], ...]   # (exo site, arm site) per cuff
    cuff_bodies: tuple[tuple[int, int], ...]


def indices(m: mujoco.MjModel) -> Indices:
    jq = lambda n: int(m.jnt_qposadr[m.joint(n).id])
    jd = lambda n: int(m.jnt_dofadr[m.joint(n).id])
    site = lambda n: m.site(n).id
    pairs = tuple((site(a), site(b)) for a, b in names.CUFF_SITES)
    return Indices(
        nq=m.nq, nv=m.nv,
        active_qpos=tuple(jq(n) for n in names.ACTIVE_JOINTS),
        active_dof=tuple(jd(n) for n in names.ACTIVE_JOINTS),
        slider_qpos=tuple(jq(n) for n in names.SLIDERS),
        slider_dof=tuple(jd(n) for n in names.SLIDERS),
        passive_qpos=tuple(jq(n) for n in names.PASSIVE_JOINTS),
        passive_dof=tuple(jd(n) for n in names.PASSIVE_JOINTS),
        gh_qpos=tuple(jq(n) for n in names.GH_JOINTS),
        gh_dof=tuple(jd(n) for n in names.GH_JOINTS),
        shoulder_qpos=jq(names.SHOULDER),
        elbow_qpos=jq(names.ELBOW),
        pronation_qpos=jq(names.PRONATION),
        humerus_body=m.body(names.HUMERUS).id,
        cuff_sites=pairs,
        cuff_bodies=tuple((int(m.site_bodyid[a]), int(m.site_bodyid[b])) for a, b in pairs),
    )


# ---------------------------------------------------------------------------
# Parameters -> model fields: the one list.

def field_updates(p: Params, sex: str = "male", xp=jnp) -> list[tuple[str, str, jnp.ndarray]]:
    """``[(model field, element name, value)]`` that a parameter set implies.

    Fields: ``body_pos``, ``body_ipos``, ``body_mass``, ``body_inertia``,
    ``site_pos`` (element = body/site name), ``dof_armature``, ``dof_damping``
    (element = joint name).  Values are arrays of ``xp``: ``jax.numpy`` (traceable, for
    :func:`apply`) or ``numpy`` (about 50x cheaper, for :func:`write_numpy`).
    """
    if xp is np:
        p = jax.tree.map(np.asarray, p)
    arm, geo = p.participant.arm, p.participant.geometry
    drives, sliders = p.device.drives, p.device.sliders
    z = lambda v: xp.stack([xp.zeros_like(v), xp.zeros_like(v), v])
    _, table = DE_LEVA_1996[sex]
    up = [("body_pos", names.P1_CARRIAGE, z(geo.d0_m)),
          ("body_pos", names.P3_CARRIAGE, z(-(geo.d0_m + geo.upper_arm_strap_m))),
          ("body_pos", names.R4_LINK, z(-(geo.d0_m + arm.upper_arm_length_m))),
          ("body_pos", names.P4_CARRIAGE, z(-geo.forearm_strap_m)),
          ("site_pos", names.UA_STRAP_SITE, z(-geo.upper_arm_strap_m)),
          ("site_pos", names.FA_STRAP_SITE, z(-geo.forearm_strap_m)),
          ("body_pos", names.FOREARM, z(-arm.upper_arm_length_m)),
          ("body_pos", names.HAND, z(-arm.forearm_length_m))]
    for body, seg, length, mass in ((names.HUMERUS, "upper_arm", arm.upper_arm_length_m, arm.upper_arm_mass_kg),
                                    (names.FOREARM, "forearm", arm.forearm_length_m, arm.forearm_mass_kg),
                                    (names.HAND, "hand", arm.hand_length_m, arm.hand_mass_kg)):
        _, _, com, r_sag, r_trans, r_long = table[seg]
        up += [("body_ipos", body, z(-com * length)),
               ("body_mass", body, mass),
               ("body_inertia", body, mass * (length * xp.array([r_sag, r_trans, r_long])) ** 2)]
    for i, j in enumerate(names.ACTIVE_JOINTS):
        up += [("dof_armature", j, drives.armature_kg_m2[i]),
               ("dof_damping", j, drives.viscous_nm_s_per_rad[i])]
    for i, j in enumerate(names.SLIDERS):
        up.append(("dof_damping", j, sliders.viscous_n_s_per_m[i]))
    for j in names.GH_JOINTS:
        up.append(("dof_damping", j, p.participant.shoulder.girdle_damping_n_s_per_m))
    return up


def _element_index(m: mujoco.MjModel, field: str, name: str) -> int:
    """Row of the model array ``field`` (``body_*``, ``site_*`` or a dof field) for the element ``name``."""
    if field.startswith("body_"):
        return m.body(name).id
    if field.startswith("site_"):
        return m.site(name).id
    return int(m.jnt_dofadr[m.joint(name).id])


def apply(mx: mjx.Model, mj: mujoco.MjModel, p: Params, sex: str = "male") -> mjx.Model:
    """Write a parameter set into an ``mjx.Model`` (pure; jit- and vmap-able).

    ``mj`` is the C model ``mx`` was put from; only its name tables are read.
    """
    ups = field_updates(p, sex)
    fields: dict[str, jnp.ndarray] = {}
    for field, name, value in ups:
        i = _element_index(mj, field, name)
        arr = fields.get(field, getattr(mx, field))
        fields[field] = arr.at[i].set(jnp.asarray(value, dtype=arr.dtype))
    return mx.replace(**fields)


def apply_numpy(mj: mujoco.MjModel, p: Params, sex: str = "male") -> mujoco.MjModel:
    """The same updates on a copy of a C ``MjModel`` (for the C reference simulation and Pinocchio)."""
    return write_numpy(copy.deepcopy(mj), p, sex)


def write_numpy(m: mujoco.MjModel, p: Params, sex: str = "male") -> mujoco.MjModel:
    """The same updates written into the C ``MjModel`` ``m`` in place (no recompilation); returns ``m``."""
    for field, name, value in field_updates(p, sex, np):
        getattr(m, field)[_element_index(m, field, name)] = value
    return m


_SPEC_ATTR = {"body_pos": ("body", "pos"), "body_ipos": ("body", "ipos"), "body_mass": ("body", "mass"),
              "body_inertia": ("body", "inertia"), "site_pos": ("site", "pos"),
              "dof_armature": ("joint", "armature"), "dof_damping": ("joint", "damping")}


def export_mjcf(p: Params, path: Path | str | None = None, side: str = "right", sex: str = "male",
                source: Path | str = SCENE_XML, *, overwrite: bool = False) -> str:
    """One self-contained MJCF string with ``p`` written in; saved to ``path`` if given.

    ``source`` may be the scene or one of its parts (``coexos.xml``, ``arm.xml``):
    updates of elements the part does not have are skipped.
    """
    spec = load_spec(side, source)
    for field, name, value in field_updates(p, sex):
        kind, attr = _SPEC_ATTR[field]
        obj = getattr(spec, kind)(name)
        if obj is None:
            continue
        if side == "left" and field in ("body_pos", "body_ipos", "site_pos"):
            value = np.asarray(value) * np.array([-1.0, 1.0, 1.0])
        value = np.asarray(value, dtype=float)
        if attr == "damping":        # MjsJoint.damping is a 3-vector; the linear term comes first
            value = np.concatenate([[value], getattr(obj, attr)[1:]])
        setattr(obj, attr, value if value.ndim else float(value))
    xml = spec.to_xml()
    if path is not None:
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True (CLI: --overwrite) to replace it")
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(xml)
        tmp.replace(path)
    return xml
