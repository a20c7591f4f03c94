"""The layers the model is built of: Linear -> LayerNorm -> SiLU blocks and MLPs of them, run with float32 or
bfloat16 matmul operands (mixed precision, see ``WorldModel.set_precision``), or each block as one autograd node
(``mlp_one_node``: for loops that run them step by step with gradients, where recording three ops per block
costs more than their arithmetic)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

aten = torch.ops.aten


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


class _LinearNormSiLU(torch.autograd.Function):
    """silu(LayerNorm(x W^T)) of x (N, n_in), W (n_out, n_in), the norm's weight and bias (n_out,): one node,
    its backward by ATen's LayerNorm and SiLU backward kernels."""

    @staticmethod
    def forward(ctx, x, W, norm_w, norm_b, eps):
        y0 = x @ W.t()
        yn, mean, rstd = torch.native_layer_norm(y0, (W.shape[0],), norm_w, norm_b, eps)
        ctx.save_for_backward(x, W, y0, yn, mean, rstd, norm_w, norm_b)
        return F.silu(yn)

    @staticmethod
    @once_differentiable
    def backward(ctx, d_out):
        x, W, y0, yn, mean, rstd, norm_w, norm_b = ctx.saved_tensors
        d_yn = aten.silu_backward(d_out, yn)
        d_y0, d_w, d_b = aten.native_layer_norm_backward(d_yn, y0, (W.shape[0],), mean, rstd, norm_w, norm_b,
                                                         [True, True, True])
        return d_y0 @ W, d_y0.t() @ x, d_w, d_b, None


def block_one_node(block: LinearNormAct, x: torch.Tensor) -> torch.Tensor:
    """``block(x)`` for x (N, n_in) as one autograd node."""
    lin, norm = block[0], block[1]
    return _LinearNormSiLU.apply(x, lin.weight, norm.weight, norm.bias, norm.eps)


def mlp_one_node(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` for an ``mlp`` and x (N, n_in), every LinearNormAct block one autograd node."""
    for layer in net:
        x = block_one_node(layer, x) if isinstance(layer, LinearNormAct) else layer(x)
    return x
