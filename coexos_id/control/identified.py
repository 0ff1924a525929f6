"""The identified model as the controller takes it: NumPy numbers and MJCF text, no JAX.

A parameter set (``model.params.Params``, JAX arrays) becomes an :class:`IdentifiedModel` once,
before a session: :meth:`IdentifiedModel.from_params` converts every leaf to a float64 NumPy array
and writes the parameters into the exoskeleton's and the arm's MJCF (``model.build.export_mjcf``,
the one place that needs JAX).  Everything after it -- the compensator, the control laws, the loop --
reads only the model's NumPy fields and builds Pinocchio from its MJCF text, so a controller
process given an :class:`IdentifiedModel` (pickled, say) never imports JAX.
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np


def numpy_tree(obj):
    """A parameter dataclass (or tree of them) as nested namespaces with float64 NumPy leaves.

    Attribute access is that of the original (``t.device.drives.coulomb_nm``); the result holds
    no JAX type, so it pickles and unpickles without JAX.
    """
    if dataclasses.is_dataclass(obj):
        return types.SimpleNamespace(**{f.name: numpy_tree(getattr(obj, f.name)) for f in dataclasses.fields(obj)})
    if isinstance(obj, types.SimpleNamespace):
        return types.SimpleNamespace(**{k: numpy_tree(v) for k, v in vars(obj).items()})
    return np.asarray(obj, dtype=float)


@dataclasses.dataclass(frozen=True)
class IdentifiedModel:
    """One participant's identified model for one side: parameters as NumPy, MJCF with them written in."""
    params: types.SimpleNamespace      # numpy_tree of a Params: .device.{sliders,drives}, .participant.{tissue,...}
    exo_mjcf: str                      # models/coexos.xml with the parameters written in
    arm_mjcf: str                      # models/arm.xml with the parameters written in
    side: str = "right"
    sex: str = "male"

    @classmethod
    def from_params(cls, p, *, side: str = "right", sex: str = "male") -> "IdentifiedModel":
        """From a ``Params`` (or anything ``export_mjcf`` takes); imports ``model.build``, hence JAX."""
        from coexos_id.model import build
        return cls(params=numpy_tree(p),
                   exo_mjcf=build.export_mjcf(p, side=side, sex=sex, source=build.MODELS_DIR / "coexos.xml"),
                   arm_mjcf=build.export_mjcf(p, side=side, sex=sex, source=build.MODELS_DIR / "arm.xml"),
                   side=side, sex=sex)
