"""Physical systems that produce sensor data, each run recorded to one MCAP file.

- ``plants.reactor``: the stirred-tank reactor: physics (``cstr``), sensors, faults, disturbances, policies,
  batched simulation and campaign recording, a Gymnasium environment (id ``plants/CSTR-v0``).
- ``plants.mujoco``: dm_control and Gymnasium rigid-body plants and their recording.
- ``plants.recording``: the MCAP recording format (the contract with ``worldmodel``).

``from plants import cstr`` is kept as a short name for ``plants.reactor.cstr`` (imported when first asked for).
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "cstr":
        from .reactor import cstr

        return cstr
    raise AttributeError(f"module 'plants' has no attribute {name!r}")
