"""The torch device a command runs on (``--device``): cpu, cuda or cuda:N, checked before any work starts."""

from __future__ import annotations

from collections.abc import Callable


def require_device(device: str, error: Callable[[str], Exception]) -> None:
    """Raise ``error(message)`` if ``device`` is a CUDA device and torch sees none (torch is imported only then)."""
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise error("--device cuda asked for, but torch sees no CUDA device")
