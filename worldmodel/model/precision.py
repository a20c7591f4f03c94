"""The matmul precision a model computes in: ``'auto'`` resolved on this machine (bfloat16 operands only where the
CPU has AMX tile units and the model is wide enough to pay for the casts)."""

from __future__ import annotations

import torch

from worldmodel.config import PRECISIONS, ModelConfig

AUTO_BFLOAT16_WIDTH = 256
"""'auto' picks bfloat16 for models at least this wide (deter or hidden units)."""


def resolve_precision(name: str, device: str | torch.device = "cpu", cfg: ModelConfig | None = None) -> str:
    """'auto' -> 'bfloat16' on a CPU with AMX tile units for a model of ``cfg`` with deter or hidden >=
    AUTO_BFLOAT16_WIDTH (None: the default size), else 'float32' (CUDA included, where the mixed precision has not
    been measured); 'float32' and 'bfloat16' stay. Raises ValueError for any other name.

    The width is where bfloat16 pays: below it the casts cost more than the small matmuls save
    (benchmarks/bench_precision.py times a reactor-sized training step both ways at widths 32, 128 and 256; the
    figures, and the accuracy of models trained either way, are in docs/results.md)."""
    if name not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {name!r}")
    if name != "auto":
        return name
    cfg = cfg or ModelConfig()
    if cfg.design == "anchored":  # computes in float32
        return "float32"
    wide = max(cfg.deter, cfg.hidden) >= AUTO_BFLOAT16_WIDTH
    return "bfloat16" if wide and torch.device(device).type == "cpu" and cpu_has_amx() else "float32"


def cpu_has_amx() -> bool:
    """Whether this CPU's AMX tile units are usable (torch enables them on first use; Linux needs a permission)."""
    try:
        return bool(torch._C._cpu._init_amx())
    except (AttributeError, RuntimeError):
        return False
