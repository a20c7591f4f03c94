"""Physical plants that produce sensor data, each run recorded to one MCAP file (never importing ``worldmodel``).

- ``files``: atomic writes (temp name, then rename) and JSON output, for both packages
- ``provenance``: versions of the packages, for metadata
- ``lock``: one writer per output folder (``FOLDER/.lock``; the shards of one campaign share it)
- ``pool``: the worker pool of the campaigns: run files, shards, chunks, processes, Ctrl-C
- ``campaign_files``: a campaign's output folder: held, checked, completed after an interruption (``--resume``)
- ``reactor``: the continuous stirred-tank reactor (id ``plants/CSTR-v0`` as a Gymnasium environment)
- ``mujoco``: the rigid-body plants (dm_control, Gymnasium)
- ``recording``: the MCAP recording format (the contract with ``worldmodel``)

``from plants import cstr`` is kept as a short name for ``plants.reactor.cstr`` (imported when first asked for).
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "cstr":
        from .reactor import cstr

        return cstr
    raise AttributeError(f"module 'plants' has no attribute {name!r}")
