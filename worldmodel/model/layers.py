"""The layers the model is built of: Linear -> LayerNorm -> SiLU blocks and MLPs of them, run with float32 or
bfloat16 matmul operands (mixed precision, see ``WorldModel.set_precision``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class LinearNormAct(nn.Sequential):
    """Linear (no bias) -> LayerNorm -> SiLU, (..., n_in) -> (..., n_out)."""

    def __init__(self, n_in: int, n_out: int):
        super().__init__(nn.Linear(n_in, n_out, bias=False), nn.LayerNorm(n_out), nn.SiLU())


def mlp(n_in: int, n_out: int, layers: int, units: int) -> nn.Sequential:
    """``layers`` LinearNormAct blocks of ``units``, then a Linear to n_out: (..., n_in) -> (..., n_out)."""
    mods, n = [], n_in
    for _ in range(layers):
        mods.append(LinearNormAct(n, units))
        n = units
    mods.append(nn.Linear(n, n_out))
    return nn.Sequential(*mods)


def mlp_apply(net: nn.Sequential, x: torch.Tensor, matmul_dtype: torch.dtype, first: int = 0) -> torch.Tensor:
    """``net[first:](x)`` for a stack of LinearNormAct layers and Linear layers, the matmuls with operands of type
    ``matmul_dtype`` (bfloat16: mixed precision; the weights, norms, activations and results stay float32, and
    autograd's backward matmuls take the same operand type)."""
    if matmul_dtype == x.dtype:
        for layer in net[first:]:
            x = layer(x)
        return x
    for layer in net[first:]:
        lin = layer[0] if isinstance(layer, LinearNormAct) else layer
        x = F.linear(x.to(matmul_dtype), lin.weight.to(matmul_dtype)).float()
        if lin.bias is not None:
            x = x + lin.bias
        if isinstance(layer, LinearNormAct):
            x = layer[2](layer[1](x))
    return x
