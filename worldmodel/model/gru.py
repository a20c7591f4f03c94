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
