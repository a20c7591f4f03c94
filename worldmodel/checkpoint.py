"""Checkpoints: model, optimiser, schedule, RNG and sampler state plus the full configuration, written atomically;
:func:`load_model` builds the trained model from one.

A checkpoint is a ``torch.save`` dict loaded with ``weights_only=True`` (no code runs on load). ``FORMAT`` and
``VERSION`` mark it; anything else is reported as a foreign or corrupt file.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import torch

from plants.files import replacing
from worldmodel.config import RunConfig, run_config_from_dict
from worldmodel.errors import CheckpointError  # noqa: F401 - raised here, importable from here
from worldmodel.model.designs import make_model
from worldmodel.model.world_model import DataSpec, WorldModel
from worldmodel.outputs import writing

FORMAT = "worldmodel-checkpoint"
VERSIONS = ("worldmodel", "torch", "numpy", "python")
"""The packages whose versions (``plants.provenance.versions``) a checkpoint records, and what is stored into one
later (the monitor's calibration) and the monitor's outputs."""
VERSION = 1
FILENAME = "checkpoint.pt"
"""A run folder's checkpoint (the latest; see :mod:`worldmodel.training.trainer`)."""

def resolve(path: str | os.PathLike) -> Path:
    """A checkpoint file, or the run folder that holds one (its ``checkpoint.pt``) -> the checkpoint file."""
    path = Path(path)
    return path / FILENAME if path.is_dir() else path


def save(path: str | os.PathLike, payload: dict) -> None:
    """Write ``payload`` (plus the format marker) to ``path`` via a temporary file and a rename; a full disk is
    ``outputs.NoSpaceError``. It is serialised in memory and written from Python: torch.save into a file reports
    a failed write as "unexpected pos", not as what went wrong."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, "version": VERSION, **payload}, buffer)
    with writing(path), replacing(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())


def load(path: str | os.PathLike, map_location: str = "cpu") -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch.load raises many kinds of error on damaged bytes
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt or foreign file: "
                              f"{type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a worldmodel checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {data.get('version')} is not supported "
                              f"(this build reads {VERSION})")
    return data


def unreadable(path: str | os.PathLike) -> CheckpointError:
    """The error for a checkpoint (at ``path``) whose configuration or data description this version cannot read."""
    return CheckpointError(f"{path}: its configuration is not readable by this version")


def run_config(state: dict, path: str | os.PathLike) -> RunConfig:
    """The run configuration of a loaded checkpoint dict (from ``path``, named in the error if it is unreadable)."""
    try:
        return run_config_from_dict(state["config"])
    except (KeyError, TypeError, ValueError):
        raise unreadable(path) from None


def load_model(path: str | os.PathLike, device: str = "cpu") -> tuple[WorldModel, dict]:
    """A trained model and its checkpoint dict (config, data description, normalisation)."""
    state = load(path, map_location=device)
    try:
        cfg = run_config_from_dict(state["config"])
        spec = DataSpec.from_dict(state["data"]["spec"])
        # the precision it was trained under (checkpoints before it was stored: the configured one)
        model = make_model(cfg.model, spec).set_precision(state.get("matmul_precision", cfg.train.precision), device)
        model.load_state_dict(state["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: checkpoint does not match this model code "
                              f"({type(exc).__name__})") from None
    return model.to(device).eval(), state
