"""The simulated rig: a quasi-static world and the sim devices fed by it.

Modules (imported on demand; this package imports nothing itself at import time):

- ``geometry``: triangle meshes and rigid transforms shared by the whole sim.
- ``catalogue``: the six simulated spatulas (``SPATULAS``, ``get_object``); stiffness is sim-only.
- ``surfaces``: the table plane and the wok, as signed-distance fields with meshes.
- ``spatula``: the contact mechanics of a bending blade (``SpatulaMechanics``, ``ContactState``,
  ``SimContactError``).
- ``world``: ``SpatulaWorld`` (one seeded, deterministic, quasi-static world step per wrist pose, ground
  truth), ``press`` and ``force_deflection_curve``.
- ``inspect``: the figures of ``rig sim inspect``.
- ``scanner``, ``nominal``, ``chain`` and the sim device servers: see their own docstrings.
"""

from __future__ import annotations

#: The object id of the simulated bike chain (what ``drivers.sim.host.CHAIN_ID`` mounts).
CHAIN_MODEL = "bike_chain"


def object_models() -> list[str]:
    """Ids of the objects the simulated world can mount (``objects.<id>.sim_model`` of a rig config): the
    spatulas of ``catalogue.SPATULAS`` and the bike chain.

    The config layer never imports the simulator: this function is the sim backend's catalogue, registered
    with :mod:`rig.config` through the ``rig.sim_catalogues`` entry point in ``pyproject.toml`` (see
    :func:`rig.config.register_sim_catalogue`)."""
    from drivers.sim.catalogue import SPATULAS

    return sorted([*SPATULAS, CHAIN_MODEL])
