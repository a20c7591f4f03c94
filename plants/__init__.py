"""Physical systems that produce sensor data, each run recorded to one MCAP file.

- ``plants.cstr``: the stirred-tank reactor's physics (four-state jacketed model, classic two-state benchmark).
- ``plants.simulate`` / ``plants.campaign``: batched simulation of many runs and their recording.
- ``plants.recording``: the MCAP recording format (the contract with ``worldmodel``).
- ``plants.gym_env``: the reactor as a Gymnasium environment, id ``plants/CSTR-v0``.
"""

__version__ = "0.1.0"
