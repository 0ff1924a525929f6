"""Native engine: the model's physics as the C MuJoCo plugin ``coexos.physics`` (see ``engine``).

Importing this package registers the plugin with MuJoCo (once per process; :func:`register`), so
any MJCF that names it loads afterwards, e.g. ``mujoco.MjModel.from_xml_path("models/scene_native.xml")``.
``import mujoco`` alone does the same where coexos-id is installed (the package's
``mujoco.plugins`` entry point), which is how ``python -m mujoco.viewer`` finds it.  The library
is compiled by the install (``pip install -e .``, ``setup.py``); a missing or stale one raises
:class:`LibraryError` saying to re-run it.

This module stays light (no JAX: mujoco imports it); the engine's functions (``native_model``,
``write_native_params``, ``rollout``, ...) are in ``coexos_id.physics.native.engine``.
"""

from coexos_id.physics.native.library import register

register()
