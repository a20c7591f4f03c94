"""The RSSM's fast path: its categorical filtering loop as one autograd Function with a hand-written backward,
and the GRU step at inference. The same maths as ``RSSM.core`` / ``RSSM._observe_loop`` in rssm.py (the
reference, selected with ``RSSM.fused = False``), to floating-point rounding; see rssm.py's docstring for why.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

aten = torch.ops.aten


def _mm_as(dtype: torch.dtype):
    """a @ b with operands of type ``dtype``, the result float32 (plain ``torch.matmul`` for float32)."""
    if dtype == torch.float32:
        return torch.matmul
    return lambda a, b: torch.matmul(a.to(dtype), b.to(dtype)).float()


def _bag(index: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Sum of the rows ``index`` (N, S) of ``table`` (rows, n) -> (N, n): a one-hot matrix times the table."""
    return F.embedding_bag(index, table, mode="sum")



class _GRUWeights:
    """The GRU's weights as the loops use them: ``weight_t`` the transposed weight (Hid + D, 3D), contiguous (the
    fast layout for x @ W^T with few rows), and the normalisation's bias with the update gate's -1 folded in. One
    sigmoid runs over all three gates (reset, candidate, update); the candidate's part of it goes unused."""

    def __init__(self, weight: torch.Tensor, norm_w: torch.Tensor, norm_b: torch.Tensor, D: int):
        self.D = D
        self.weight_t = weight.detach().t().contiguous()
        self.norm_w = norm_w.detach()
        self.norm_b = norm_b.detach().clone()
        self.norm_b[2 * D:] -= 1.0


def _gru_step(w: _GRUWeights, x: torch.Tensor, h: torch.Tensor, eps: float, out: torch.Tensor) -> torch.Tensor:
    """The GRU at inference: h' = u * tanh(r * c) + (1 - u) * h, written into ``out``."""
    D = w.D
    g = F.layer_norm(torch.cat([x, h], -1) @ w.weight_t, (3 * D,), w.norm_w, w.norm_b, eps)
    s = torch.sigmoid(g)
    return torch.lerp(h, torch.tanh(s[:, :D] * g[:, D:2 * D]), s[:, 2 * D:], out=out)


class _FusedObserve(torch.autograd.Function):
    """The categorical filtering loop, forward and backward, for inputs prepared by ``RSSM._observe_fused``.

    Per step t (time-major inside): x0 = [z_{t-1}, a_{t-1}] W_in^T, for t >= 1 one ``embedding_bag`` over the rows of
    W_in^T (z_{t-1}'s hot classes with weight keep_t, the action rows with weight a_{t-1}, both 0 where a sequence
    restarts), at t = 0 from the state's z and a; x1 = silu(LN(x0)); g = LN([x1, h_{t-1}] W_gru^T) -> h_t
    (reset, candidate, update gates; h_{t-1} reset to tanh(h0) where a sequence restarts);
    post_t = silu(LN([h_t, e_t] W_post^T)) W_po^T + b_po; z_t = one-hot sample of post_t (inverse CDF with the given
    uniforms, or argmax).
    Inputs: embed (B, T, E), a_prev (B, T, A) the actions each step sees, z0 (B, Z) or None, h_start (B, D),
    h_init (D,), the parameters, keep (B, T, 1) = not is_first, resets (list of bool: steps with a restart),
    uniform (T, B, S, 1) or None, sizes (with the operand type of the matmuls over all steps at once: the
    embedding part of the posterior, the outside gradients, the weight gradients), save (record for the backward).
    Returns h (B, T, D), post (B, T, P), z (B, T, Z) and z's hot rows (B, T, S). z is straight-through: its
    gradient goes to the probabilities, times 1 - unimix (the slope of the mixture).

    The backward loop runs only what carries the gradient through time: the GRU's gates enter as their partial
    derivatives dh_t/dg and dh_t/dh_{t-1}, computed for all steps at once before it, and the outside gradients
    (of h, post, z) enter as the bias of matmuls that run anyway; every weight gradient is one matmul over B x T.
    """

    @staticmethod
    def forward(ctx, embed, a_prev, z0, h_start, h_init, W_in, W_gru, g_w, g_b, n1_w, n1_b, W_post, n3_w, n3_b,
                W_po, b_po, keep, resets, uniform, sizes, save):
        S, K, unimix, eps1, eps2, eps3, lo = sizes
        ctx.set_materialize_grads(False)  # no zero gradients for the outputs without one (z_index, the probs)
        B, T = embed.shape[:2]
        D, A, Z, Hid = h_start.shape[-1], a_prev.shape[-1], S * K, W_in.shape[0]
        P = W_po.shape[0]
        D2, D3 = 2 * D, 3 * D
        dev = embed.device
        gru = _GRUWeights(W_gru, g_w, g_b, D)
        W_z, W_a, W_ph, W_pe = W_in[:, :Z], W_in[:, Z:], W_post[:, :D], W_post[:, D:]
        table = W_in.t().contiguous()  # (Z + A, Hid): the one-hot rows, then the action rows
        Wg_t, Wph_t, Wpo_t = gru.weight_t, W_ph.t().contiguous(), W_po.t().contiguous()
        ep_ = (F.linear(embed, W_pe) if lo == embed.dtype else _mm_as(lo)(embed, W_pe.t())).unbind(1)  # the embedding part of the posterior's first layer, all steps
        x_first = F.linear(a_prev[:, 0], W_a)  # step 0's input layer: a_{-1} and z_{-1} of the state
        if z0 is not None:
            x_first = x_first.addmm_(z0, W_z.t())
        # the bags of step t: z_{t-1}'s S rows (written by the sampling at t - 1), then the A action rows
        bag_idx = torch.empty(T + 1, B, S + A, dtype=torch.long, device=dev)
        bag_idx[:, :, S:] = torch.arange(Z, Z + A, device=dev)
        bag_w = torch.cat([keep.transpose(0, 1).expand(T, B, S), a_prev.transpose(0, 1)], -1).contiguous()
        bag_offsets = torch.arange(0, B * (S + A), S + A, device=dev)
        offsets = torch.arange(0, Z, K, device=dev)
        uniform_k = embed.new_full((), 1.0 / K)
        new = embed.new_empty
        # preallocated results, and their per-step views made once
        XH = new(T + 1, B, Hid + D)  # XH[t] = [x1_t, h_{t-1}] (the GRU's input); XH[t + 1][:, Hid:] = h_t
        XH[0, :, Hid:] = h_start
        SIG, RC, C, G, P1, P1S, POST = new(T, B, D3), new(T, B, D), new(T, B, D), new(T, B, D3), new(T, B, Hid), \
            new(T, B, Hid), new(T, B, P)
        SM, MIX = new(T, B, S, K), new(T, B, S, K)  # the posterior's softmax and unimix probabilities, for the KL
        cdf, drawn = new(B, S, K - 1), torch.empty(B, S, 1, dtype=torch.long, device=dev)
        mix_, mix_head_, k_drawn = MIX.unbind(0), MIX[..., :-1].unbind(0), drawn.view(B, S)
        xh_, x1_, hin_ = XH.unbind(0), XH[:, :, :Hid].unbind(0), XH[:, :, Hid:].unbind(0)
        sig_, r_, u_gate_, rc_, c_ = (SIG.unbind(0), SIG[..., :D].unbind(0), SIG[..., D2:].unbind(0), RC.unbind(0),
                                      C.unbind(0))
        g_, p1_, p1s_, post_, post3_, sm_ = (G.unbind(0), P1.unbind(0), P1S.unbind(0), POST.unbind(0),
                                             POST.view(T, B, S, K).unbind(0), SM.unbind(0))
        bag_i_, bag_w_, drawn_to_ = (bag_idx.view(T + 1, -1).unbind(0), bag_w.view(T, -1).unbind(0),
                                     bag_idx[:, :, :S].unbind(0))
        u_ = uniform.unbind(0) if uniform is not None else None
        X0, X0N, M1, R1, M2, R2, P1N, M3, R3 = ([] for _ in range(9))
        raw = {}  # h_{t-1} before a reset at t (XH then holds the reset state)
        native_ln, silu, sigmoid, tanh, mul, lerp, addmm, mm, softmax, bag, add, searchsorted, cumsum = (
            torch.native_layer_norm, torch._C._nn.silu, torch.sigmoid, torch.tanh, torch.mul, torch.lerp,
            torch.addmm, torch.mm, torch._softmax, torch.embedding_bag, torch.add, torch.searchsorted, torch.cumsum)
        for t in range(T):
            h_in = hin_[t]
            if resets[t]:
                kt = keep[:, t]
                if t > 0:
                    raw[t - 1] = h_in.clone()
                h_in.copy_(h_in * kt + h_init * (1.0 - kt))
            x0 = x_first if t == 0 else bag(table, bag_i_[t], bag_offsets, False, 0, False, bag_w_[t])[0]
            x0n, m1, r1 = native_ln(x0, (Hid,), n1_w, n1_b, eps1)
            silu(x0n, out=x1_[t])
            gn, m2, r2 = native_ln(mm(xh_[t], Wg_t, out=g_[t]), (D3,), gru.norm_w, gru.norm_b, eps2)
            sigmoid(gn, out=sig_[t])  # reset, (candidate), update
            h = lerp(h_in, tanh(mul(r_[t], gn[:, D:D2], out=rc_[t]), out=c_[t]), u_gate_[t], out=hin_[t + 1])
            p1n, m3, r3 = native_ln(addmm(ep_[t], h, Wph_t, out=p1_[t]), (Hid,), n3_w, n3_b, eps3)
            addmm(b_po, silu(p1n, out=p1s_[t]), Wpo_t, out=post_[t])
            lerp(softmax(post3_[t], -1, False, out=sm_[t]), uniform_k, unimix, out=mix_[t])  # unimix
            if u_ is None:
                add(mix_[t].argmax(-1), offsets, out=drawn_to_[t + 1])
            else:
                searchsorted(cumsum(mix_head_[t], -1, out=cdf), u_[t], out=drawn)
                add(k_drawn, offsets, out=drawn_to_[t + 1])
            X0.append(x0)
            X0N.append(x0n)
            M1.append(m1)
            R1.append(r1)
            M2.append(m2)
            R2.append(r2)
            P1N.append(p1n)
            M3.append(m3)
            R3.append(r3)
        H_all = XH[1:, :, Hid:].clone()  # (T, B, D) every h_t
        for t, v in raw.items():
            H_all[t] = v
        z_index = bag_idx[1:, :, :S].transpose(0, 1)  # (B, T, S)
        z_seq = embed.new_zeros(B, T, Z).scatter_(-1, z_index, 1.0)
        if save:
            ctx.sizes, ctx.resets, ctx.gru = sizes, resets, gru
            ctx.lists = (X0, X0N, M1, R1, M2, R2, P1N, M3, R3)
            ctx.save_for_backward(XH, H_all, SIG, RC, C, G, P1, P1S, SM, z_seq, embed, a_prev, z0, keep, W_in,
                                  W_post, W_gru, W_po, n1_w, n1_b, n3_w, n3_b)
        # (B, T, S, K), contiguous: the KL's elementwise passes over them run fastest that way
        probs, mixed = SM.transpose(0, 1).contiguous(), MIX.transpose(0, 1).contiguous()
        ctx.mark_non_differentiable(z_index, probs, mixed)
        return H_all.transpose(0, 1).contiguous(), POST.transpose(0, 1).contiguous(), z_seq, z_index, probs, mixed

    @staticmethod
    @once_differentiable
    def backward(ctx, d_h, d_post, d_z, *_):
        (XH, H_all, SIG, RC, C, G, P1, P1S, SM, z_seq, embed, a_prev, z0, keep, W_in, W_post, W_gru, W_po, n1_w,
         n1_b, n3_w, n3_b) = ctx.saved_tensors
        S, K, unimix, eps1, eps2, eps3, lo = ctx.sizes
        mm_lo = _mm_as(lo)
        T, B, D = H_all.shape
        if d_h is None:  # outputs that got no gradient (grads are not materialised)
            d_h = H_all.new_zeros(B, T, D)
        if d_post is None:
            d_post = H_all.new_zeros(B, T, W_po.shape[0])
        if d_z is None:
            d_z = torch.zeros_like(z_seq)
        resets, gru = ctx.resets, ctx.gru
        g_w, g_b = gru.norm_w, gru.norm_b
        x0_, x0n_, m1_, r1_, m2_, r2_, p1n_, m3_, r3_ = ctx.lists
        T, B, D = H_all.shape
        Hid, P, Z, A = XH.shape[-1] - D, W_po.shape[0], z_seq.shape[-1], a_prev.shape[-1]
        D2, D3 = 2 * D, 3 * D
        N = T * B
        dtype = XH.dtype
        new = XH.new_empty
        W_z, W_a, W_ph, W_pe = W_in[:, :Z], W_in[:, Z:], W_post[:, :D], W_post[:, D:]
        g_, p1_, sm_ = G.unbind(0), P1.unbind(0), SM.unbind(0)
        # the GRU's partial derivatives, all steps at once: h = h_in + u (c - h_in), c = tanh(r g_c) = tanh(rc)
        r, u = SIG[..., :D], SIG[..., D2:]
        jac = new(T, B, 3, D)  # dh/dg: reset, candidate, update
        dc_da = aten.tanh_backward(u, C)  # u (1 - c^2) = dh/d(rc)
        jr = torch.mul(dc_da, RC, out=jac[:, :, 0])
        jr.addcmul_(jr, r, value=-1.0)  # dh/dg_r = dh/d(rc) g_c r (1 - r) = dh/d(rc) rc (1 - r)
        torch.mul(dc_da, r, out=jac[:, :, 1])  # dh/dg_c
        aten.sigmoid_backward.grad_input(torch.sub(C, XH[:T, :, Hid:]), u, grad_input=jac[:, :, 2])  # dh/dg_u
        jac_ = jac.unbind(0)
        omu_ = torch.sub(1.0, u).unbind(0)  # dh/dh_in, directly
        # outside gradients: of h_{t-1} as the bias of step t's matmul to [x1, h_{t-1}], of z_t and post_t likewise
        bias = XH.new_zeros(T, B, Hid + D)
        dH = d_h.transpose(0, 1)
        bias[1:, :, Hid:] = dH[:-1]
        for t in range(1, T):
            if resets[t]:  # added after the reset's mask instead
                bias[t] = 0.0
        bias_ = bias.unbind(0)
        slope = 1.0 - unimix  # the straight-through slope of the mixture, (1 - unimix) d probs / d softmax
        dZ_ = d_z.unbind(1)
        ext_ = mm_lo(d_post, W_po).unbind(1)  # (B, Hid) per step: the outside gradient of post_t via W_po
        Wz_s = W_z * slope
        DP1, DG, DX0 = ([None] * T for _ in range(3))
        DL, DGN, DP1N, DX0N = new(T, B, P), new(T, B, D3), new(T, B, Hid), new(T, B, Hid)
        dl_, dl3_, dgn_, dgn3_, dp1n_, dx0n_ = (DL.unbind(0), DL.view(T, B, S, K).unbind(0), DGN.unbind(0),
                                                DGN.view(T, B, 3, D).unbind(0), DP1N.unbind(0), DX0N.unbind(0))
        DZ, DHB, DXH = new(B, P), new(B, D), new(B, Hid + D)
        dz3, dh_col, dxh_x, dxh_h = DZ.view(B, S, K), DHB.unsqueeze(1), DXH[:, :Hid], DXH[:, Hid:]
        ln_bwd, silu_bwd, sm_bwd = (aten.native_layer_norm_backward, aten.silu_backward.grad_input,
                                    torch._softmax_backward_data)
        addmm, addcmul, mul = torch.addmm, torch.addcmul, torch.mul
        only_input = [True, False, False]
        d_init = None
        dh, dx0_next = dH[T - 1], None
        for t in reversed(range(T)):
            if dx0_next is None:
                mul(dZ_[t], slope, out=DZ)
            else:
                addmm(dZ_[t], dx0_next, Wz_s, beta=slope, out=DZ)
            sm_bwd(dz3, sm_[t], -1, dtype, grad_input=dl3_[t])
            dp1n = silu_bwd(addmm(ext_[t], dl_[t], W_po), p1n_[t], grad_input=dp1n_[t])
            dp1 = ln_bwd(dp1n, p1_[t], (Hid,), m3_[t], r3_[t], n3_w, n3_b, only_input)[0]
            addmm(dh, dp1, W_ph, out=DHB)
            dgn = mul(dh_col, jac_[t], out=dgn3_[t])
            dg = ln_bwd(dgn_[t], g_[t], (D3,), m2_[t], r2_[t], g_w, g_b, only_input)[0]
            addmm(bias_[t], dg, W_gru, out=DXH)  # (B, Hid + D)
            dh = addcmul(dxh_h, DHB, omu_[t])
            dx0n = silu_bwd(dxh_x, x0n_[t], grad_input=dx0n_[t])
            dx0 = ln_bwd(dx0n, x0_[t], (Hid,), m1_[t], r1_[t], n1_w, n1_b, only_input)[0]
            dx0_next = dx0
            if resets[t]:
                kt = keep[:, t]
                part = (dh * (1.0 - kt)).sum(0)
                d_init = part if d_init is None else d_init + part
                dh = dh * kt
                dx0_next = dx0 * kt
                if t > 0:
                    dh = dh + dH[t - 1]
            DP1[t], DG[t], DX0[t] = dp1, dg, dx0
        del dgn
        # weight gradients, batched over all steps
        st = lambda xs: xs.view(N, -1) if isinstance(xs, torch.Tensor) else torch.stack(xs).view(N, -1)  # noqa
        d_post_all = DL.add_(d_post.transpose(0, 1)).view(N, P)
        dW_po = mm_lo(d_post_all.t(), st(P1S))
        db_po = d_post_all.sum(0)
        _, dn3_w, dn3_b = ln_bwd(st(DP1N), st(P1), (Hid,), st(m3_), st(r3_), n3_w, n3_b, [False, True, True])
        DP1 = torch.stack(DP1)  # (T, B, Hid): the gradient of the posterior's first matmul, h and e parts
        dW_post = torch.cat([mm_lo(DP1.view(N, Hid).t(), H_all.view(N, D)),
                             mm_lo(DP1.view(N, Hid).t(), embed.transpose(0, 1).reshape(N, -1))], 1)
        d_embed = mm_lo(DP1.view(N, Hid), W_pe).view(T, B, -1).transpose(0, 1) if ctx.needs_input_grad[0] else None
        _, dg_w, dg_b = ln_bwd(st(DGN), st(G), (D3,), st(m2_), st(r2_), g_w, g_b, [False, True, True])
        dW_gru = mm_lo(st(DG).t(), XH[:T].view(N, Hid + D))
        _, dn1_w, dn1_b = ln_bwd(st(DX0N), st(x0_), (Hid,), st(m1_), st(r1_), n1_w, n1_b, [False, True, True])
        # the input layer: x0_t = z_{t-1} W_z^T + a_{t-1} W_a^T, for t >= 1 with keep_t on the z part (on a_prev
        # already); z_{-1} = z0 at t = 0
        DX0 = torch.stack(DX0)  # (T, B, Hid)
        dW_a = DX0.view(N, Hid).t() @ a_prev.transpose(0, 1).reshape(N, A)
        d_a = torch.matmul(DX0.transpose(0, 1), W_a) if ctx.needs_input_grad[1] else None
        dx0_z = DX0[1:].view(-1, Hid)
        if any(resets[1:]):
            dx0_z = dx0_z * keep[:, 1:].transpose(0, 1).reshape(-1, 1)
        dW_z = mm_lo(dx0_z.t(), z_seq[:, :-1].transpose(0, 1).reshape(-1, Z))  # z_{t-1}, t >= 1
        d_z0 = None
        if z0 is not None:
            dW_z = dW_z.addmm_(DX0[0].t(), z0)
            d_z0 = DX0[0] @ W_z if ctx.needs_input_grad[2] else None
        return (d_embed, d_a, d_z0, dh, d_init, torch.cat([dW_z, dW_a], 1), dW_gru, dg_w, dg_b, dn1_w, dn1_b,
                dW_post, dn3_w, dn3_b, dW_po, db_po,
                None, None, None, None, None)
