"""The RSSM's recurrent cell (DreamerV3's normalised GRU): h_t from the input x_t and h_{t-1}.

    g    = LN([x_t, h_{t-1}] W^T)                 (B, 3D): reset, candidate, update parts, one LayerNorm over all
    r, u = sigmoid(g_r), sigmoid(g_u - 1)          the update gate biased by -1 (keep h)
    h_t  = u tanh(r g_c) + (1 - u) h_{t-1}         computed as lerp(h_{t-1}, tanh(r g_c), u)

The -1 is folded into the LayerNorm's bias and one sigmoid runs over all three parts (the candidate's goes unused).
Every path computes the cell with ``GRUCell``: the plain autograd loop, the fused filtering loop (whose hand-written
backward differentiates these lines), and both imagination loops. Shapes: B batch, D = deter, Hid = hidden.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

aten = torch.ops.aten


def folded_bias(norm_b: torch.Tensor) -> torch.Tensor:
    """The LayerNorm's bias (3D,) with the update gate's -1 folded in."""
    D = norm_b.shape[0] // 3
    return norm_b - torch.cat([norm_b.new_zeros(2 * D), norm_b.new_ones(D)])


class GRUCell:
    """The cell of a GRU weight W (3D, Hid + D) and LayerNorm (weight, bias (3D,), eps). ``weight_t`` is W^T
    (Hid + D, 3D), contiguous: the fast layout for [x, h] W^T with few rows. Differentiable where the weights are
    (the plain loop builds it with grad enabled)."""

    def __init__(self, weight: torch.Tensor, norm_w: torch.Tensor, norm_b: torch.Tensor, eps: float):
        self.D = weight.shape[0] // 3
        self.weight_t = weight.t().contiguous()
        self.norm_w, self.norm_b, self.eps = norm_w, folded_bias(norm_b), eps

    def gates(self, g: torch.Tensor):
        """(normalised gates, mean, rstd) of g = [x, h] W^T (B, 3D): LN's output (B, 3D) and its statistics (B, 1),
        which a backward needs."""
        return torch.native_layer_norm(g, (3 * self.D,), self.norm_w, self.norm_b, self.eps)

    def update(self, gn: torch.Tensor, h: torch.Tensor, sig: torch.Tensor | None = None,
               rc: torch.Tensor | None = None, c: torch.Tensor | None = None,
               out: torch.Tensor | None = None) -> torch.Tensor:
        """h_t (B, D) from the normalised gates gn (B, 3D) and h_{t-1} (B, D). Buffers to write into, where given:
        sig (B, 3D) the sigmoid of all parts, rc = r g_c and c = tanh(rc) (B, D), out h_t (B, D)."""
        D = self.D
        s = torch.sigmoid(gn, out=sig)
        c = torch.tanh(torch.mul(s[..., :D], gn[..., D:2 * D], out=rc), out=c)
        return torch.lerp(h, c, s[..., 2 * D:], out=out)

    def __call__(self, x: torch.Tensor, h: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """h_t (B, D) from x_t (B, Hid) and h_{t-1} (B, D), written into ``out`` where given."""
        return self.update(self.gates(torch.cat([x, h], -1) @ self.weight_t)[0], h, out=out)


def partials(sig: torch.Tensor, rc: torch.Tensor, c: torch.Tensor, h_in: torch.Tensor):
    """The cell's partial derivatives for a hand-written backward, any leading shape (...): dh/dg (..., 3, D) for
    the reset, candidate and update parts of the normalised gates, and dh/dh_in (..., D) = 1 - u, from the forward's
    sig (..., 3D), rc, c and h_{t-1} (..., D) (``update``'s buffers)::

        dh/dg_r = u (1 - c^2) rc (1 - r),  dh/dg_c = u (1 - c^2) r,  dh/dg_u = (c - h_in) u (1 - u)
    """
    D = c.shape[-1]
    r, u = sig[..., :D], sig[..., 2 * D:]
    jac = c.new_empty(*c.shape[:-1], 3, D)
    dc_da = aten.tanh_backward(u, c)  # u (1 - c^2) = dh/d(rc)
    jr = torch.mul(dc_da, rc, out=jac[..., 0, :])
    jr.addcmul_(jr, r, value=-1.0)
    torch.mul(dc_da, r, out=jac[..., 1, :])
    aten.sigmoid_backward.grad_input(torch.sub(c, h_in), u, grad_input=jac[..., 2, :])
    return jac, torch.sub(1.0, u)


class _GRUStep(torch.autograd.Function):
    """h_t (B, D) of x_t (B, Hid), h_{t-1} (B, D), the GRU weight W (3D, Hid + D) and its LayerNorm's weight and
    (unfolded) bias (3D,) as one autograd node; the backward differentiates ``GRUCell``'s lines by hand:

        h = h_in + u (c - h_in),  c = tanh(r g_c),  r, u = sigmoid(g_r), sigmoid(g_u - 1)
        dh_in = dh (1 - u) + [x, h_in]'s share of dg W,  dg_u = dh (c - h_in) u (1 - u),
        dg_c = dh u (1 - c^2) r,  dg_r = dh u (1 - c^2) g_c r (1 - r)
    """

    @staticmethod
    def forward(ctx, x, h, W, norm_w, norm_b, eps):
        D = h.shape[-1]
        xh = torch.cat([x, h], -1)
        g = xh @ W.t()
        gn, mean, rstd = torch.native_layer_norm(g, (3 * D,), norm_w, folded_bias(norm_b), eps)
        s = torch.sigmoid(gn)
        r, u = s[:, :D], s[:, 2 * D:]
        c = torch.tanh(r * gn[:, D:2 * D])
        ctx.save_for_backward(xh, W, g, gn, mean, rstd, s, c, norm_w, norm_b)
        ctx.eps = eps
        return torch.lerp(h, c, u)

    @staticmethod
    @once_differentiable
    def backward(ctx, dh_out):
        xh, W, g, gn, mean, rstd, s, c, norm_w, norm_b = ctx.saved_tensors
        D = dh_out.shape[-1]
        Hid = xh.shape[-1] - D
        h = xh[:, Hid:]
        r, u = s[:, :D], s[:, 2 * D:]
        dc = dh_out * u
        d_rc = dc * (1 - c * c)
        d_gn = torch.cat([d_rc * gn[:, D:2 * D] * r * (1 - r), d_rc * r, dh_out * (c - h) * u * (1 - u)], -1)
        d_g, d_w, d_b = aten.native_layer_norm_backward(d_gn, g, (3 * D,), mean, rstd, norm_w,
                                                        folded_bias(norm_b), [True, True, True])
        d_xh = d_g @ W
        return d_xh[:, :Hid], d_xh[:, Hid:] + dh_out * (1 - u), d_g.t() @ xh, d_w, d_b, None


def gru_step_one_node(gru: torch.nn.Linear, norm: torch.nn.LayerNorm, x: torch.Tensor, h: torch.Tensor):
    """``GRUCell``'s h_t (B, D) of x_t (B, Hid) and h_{t-1} (B, D) as one autograd node (``_GRUStep``)."""
    return _GRUStep.apply(x, h, gru.weight, norm.weight, norm.bias, norm.eps)
