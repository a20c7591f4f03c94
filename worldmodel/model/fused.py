"""The RSSM's fast kernels for categorical latents: the filtering loop as one autograd Function with a hand-written
backward (``observe_categorical``), and imagination into preallocated buffers (``imagine_categorical``). They compute
the model of rssm.py's plain loops (``RSSM.fused = False``, the reference) with the same GRU cell (gru.py) and
latent distribution (latent.py), and differ from them only in floating-point rounding (tests/test_fused.py).

* ``observe_categorical`` runs the whole time loop inside ``_FusedObserve``. Its forward writes every step's
  results into preallocated buffers; its backward loop computes only what carries the gradient through time, with
  ATen's own LayerNorm / SiLU / softmax backward kernels and the GRU's partial derivatives precomputed for all steps
  at once; every weight gradient is one matmul over B x T afterwards.
* What depends only on inputs known before the loop runs outside it, batched: the embedding part of the
  posterior's first layer, the uniforms of the samples (on the CPU the very numbers that drawing them step by step
  gives).
* A one-hot z times a matrix is a sum of ``stoch`` rows (``embedding_bag``); the action part of the input layer
  rides along as rows weighted by a_t. Matmuls with few rows use transposed, contiguous weight copies.
* The KL balancing terms come from one pass over both distributions (``latent.kl_terms``), with the posterior's
  probabilities that the loop computed.

Shapes: B batch, T time, H horizon, D = deter, Hid = hidden, S = stoch, K = classes, Z = S K, P = Z, A actions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from . import latent
from .gru import GRUCell
from .gru import partials as gru_partials

aten = torch.ops.aten


class LatentLinear(torch.autograd.Function):
    """cat([h, z]) @ W^T for a one-hot z (N, Z), W = [W_h, W_z] (U, D + Z): h @ W_h^T plus a sum of the rows
    ``index`` (N, S) of W_z^T, without the concatenation and without the dense matmul over the one-hot part.

    Backward: the gradient to z is the dense dy @ W_z (the straight-through estimator needs all of it), the weight's
    [dy^T h, dy^T z] is written into one tensor (no zero-filled slice gradients to add up).
    """

    @staticmethod
    def forward(ctx, h, z, index, weight, lo):
        ctx.save_for_backward(h, z, weight)
        ctx.lo = lo
        D = h.shape[-1]
        x = latent.bag(index, weight[:, D:].t().contiguous())
        if lo == h.dtype:
            return x.addmm_(h, weight[:, :D].t())
        return x.add_(torch.mm(h.to(lo), weight[:, :D].t().to(lo)))

    @staticmethod
    @once_differentiable
    def backward(ctx, dy):
        h, z, weight = ctx.saved_tensors
        lo, D = ctx.lo, h.shape[-1]
        mm = torch.mm if lo == dy.dtype else lambda a, b: torch.mm(a.to(lo), b.to(lo)).float()
        dh = mm(dy, weight[:, :D]) if ctx.needs_input_grad[0] else None
        dz = mm(dy, weight[:, D:]) if ctx.needs_input_grad[1] else None
        dw = None
        if ctx.needs_input_grad[3]:
            dyt = dy.t()
            dw = torch.cat([mm(dyt, h), mm(dyt, z)], 1)
        return dh, dz, None, dw, None



def _mm_as(dtype: torch.dtype):
    """a @ b with operands of type ``dtype``, the result float32 (plain ``torch.matmul`` for float32)."""
    if dtype == torch.float32:
        return torch.matmul
    return lambda a, b: torch.matmul(a.to(dtype), b.to(dtype)).float()


def observe_categorical(rssm, embed, action, is_first, resets, h, z, a, init_h, mode):
    """``RSSM.observe``'s loop for categorical z as one autograd Function (``_FusedObserve``); what depends only on
    the inputs is computed before it. embed (B, T, E), action (B, T, A), is_first (B, T), resets (T bools: steps
    where some sequence restarts), the state h (B, D), z (B, Z), a (B, A) before step 0, init_h (D,) the reset h.
    Returns the posterior {"h", "z", "post", "z_index", "post_probs"} (see ``RSSM.observe``)."""
    cfg = rssm.cfg
    keep = (~is_first).to(embed.dtype).unsqueeze(-1)  # (B, T, 1)
    # the actions a_{t-1} that step t sees (the state's a at t = 0), zeroed where a sequence restarts
    a_prev = torch.cat([a.unsqueeze(1).to(action.dtype), action[:, :-1]], 1)
    if any(resets):
        a_prev = a_prev * keep
    z0 = None  # z_{-1} of a given state (the initial z is zero)
    if z.requires_grad or bool(z.any()):
        z0 = z * keep[:, 0] if resets[0] else z
    uniform = None if mode else latent.uniforms((embed.shape[1], embed.shape[0], cfg.stoch), embed)
    n1, gn, n3, out = rssm.img_in[1], rssm.gru_norm, rssm.post_net[0][1], rssm.post_net[1]
    h_seq, post, z_seq, z_index, probs, mixed = _FusedObserve.apply(
        embed, a_prev, z0, h, init_h, rssm.img_in[0].weight, rssm.gru.weight, gn.weight, gn.bias, n1.weight,
        n1.bias, rssm.post_net[0][0].weight, n3.weight, n3.bias, out.weight, out.bias, keep, resets, uniform,
        (cfg.stoch, cfg.classes, cfg.unimix, n1.eps, gn.eps, n3.eps, rssm.matmul_dtype), torch.is_grad_enabled())
    return {"h": h_seq, "z": z_seq, "post": post, "z_index": z_index, "post_probs": (probs, mixed)}


class _FusedObserve(torch.autograd.Function):
    """The categorical filtering loop, forward and backward, for inputs prepared by ``observe_categorical``.

    Per step t (time-major inside): x0 = [z_{t-1}, a_{t-1}] W_in^T, for t >= 1 one ``embedding_bag`` over the rows of
    W_in^T (z_{t-1}'s hot classes with weight keep_t, the action rows with weight a_{t-1}, both 0 where a sequence
    restarts), at t = 0 from the state's z and a; x1 = silu(LN(x0)); h_t = ``GRUCell`` of [x1, h_{t-1}] W_gru^T
    (h_{t-1} reset to tanh(h0) where a sequence restarts); post_t = silu(LN([h_t, e_t] W_post^T)) W_po^T + b_po;
    z_t = a one-hot sample of post_t (``latent.categorical_probs``, ``latent.sample_index`` with the given uniforms,
    or argmax).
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
        D3 = 3 * D
        dev = embed.device
        gru = GRUCell(W_gru, g_w, g_b, eps2)
        W_z, W_a, W_ph, W_pe = W_in[:, :Z], W_in[:, Z:], W_post[:, :D], W_post[:, D:]
        table = W_in.t().contiguous()  # (Z + A, Hid): the one-hot rows, then the action rows
        Wg_t, Wph_t, Wpo_t = gru.weight_t, W_ph.t().contiguous(), W_po.t().contiguous()
        # the embedding part of the posterior's first layer, all steps
        ep_ = (F.linear(embed, W_pe) if lo == embed.dtype else _mm_as(lo)(embed, W_pe.t())).unbind(1)
        x_first = F.linear(a_prev[:, 0], W_a)  # step 0's input layer: a_{-1} and z_{-1} of the state
        if z0 is not None:
            x_first = x_first.addmm_(z0, W_z.t())
        # the bags of step t: z_{t-1}'s S rows (written by the sampling at t - 1), then the A action rows
        bag_idx = torch.empty(T + 1, B, S + A, dtype=torch.long, device=dev)
        bag_idx[:, :, S:] = torch.arange(Z, Z + A, device=dev)
        bag_w = torch.cat([keep.transpose(0, 1).expand(T, B, S), a_prev.transpose(0, 1)], -1).contiguous()
        bag_offsets = torch.arange(0, B * (S + A), S + A, device=dev)
        offsets = latent.class_offsets(S, K, dev)
        new = embed.new_empty
        # preallocated results, and their per-step views made once
        XH = new(T + 1, B, Hid + D)  # XH[t] = [x1_t, h_{t-1}] (the GRU's input); XH[t + 1][:, Hid:] = h_t
        XH[0, :, Hid:] = h_start
        SIG, RC, C, G, P1, P1S, POST = new(T, B, D3), new(T, B, D), new(T, B, D), new(T, B, D3), new(T, B, Hid), \
            new(T, B, Hid), new(T, B, P)
        SM, MIX = new(T, B, S, K), new(T, B, S, K)  # the posterior's softmax and unimix probabilities, for the KL
        cdf, drawn = new(B, S, K - 1), torch.empty(B, S, 1, dtype=torch.long, device=dev)
        mix_ = MIX.unbind(0)
        xh_, x1_, hin_ = XH.unbind(0), XH[:, :, :Hid].unbind(0), XH[:, :, Hid:].unbind(0)
        sig_, rc_, c_ = SIG.unbind(0), RC.unbind(0), C.unbind(0)
        g_, p1_, p1s_, post_, sm_ = G.unbind(0), P1.unbind(0), P1S.unbind(0), POST.unbind(0), SM.unbind(0)
        bag_i_, bag_w_, drawn_to_ = (bag_idx.view(T + 1, -1).unbind(0), bag_w.view(T, -1).unbind(0),
                                     bag_idx[:, :, :S].unbind(0))
        u_ = uniform.unbind(0) if uniform is not None else None
        X0, X0N, M1, R1, M2, R2, P1N, M3, R3 = ([] for _ in range(9))
        raw = {}  # h_{t-1} before a reset at t (XH then holds the reset state)
        native_ln, silu, addmm, mm, bag, add = (torch.native_layer_norm, torch._C._nn.silu, torch.addmm, torch.mm,
                                                torch.embedding_bag, torch.add)
        probabilities, sample_index = latent.categorical_probs, latent.sample_index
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
            gn, m2, r2 = gru.gates(mm(xh_[t], Wg_t, out=g_[t]))
            h = gru.update(gn, h_in, sig_[t], rc_[t], c_[t], out=hin_[t + 1])
            p1n, m3, r3 = native_ln(addmm(ep_[t], h, Wph_t, out=p1_[t]), (Hid,), n3_w, n3_b, eps3)
            addmm(b_po, silu(p1n, out=p1s_[t]), Wpo_t, out=post_[t])
            mixed = probabilities(post_[t], S, K, unimix, softmax_out=sm_[t], out=mix_[t])[1]
            add(sample_index(mixed, None if u_ is None else u_[t], cdf, drawn), offsets, out=drawn_to_[t + 1])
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
        z_seq = latent.one_hot(z_index, Z, embed)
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
        D3 = 3 * D
        N = T * B
        dtype = XH.dtype
        new = XH.new_empty
        W_z, W_a, W_ph, W_pe = W_in[:, :Z], W_in[:, Z:], W_post[:, :D], W_post[:, D:]
        g_, p1_, sm_ = G.unbind(0), P1.unbind(0), SM.unbind(0)
        # the GRU's partial derivatives, all steps at once: h = h_in + u (c - h_in), c = tanh(r g_c) = tanh(rc)
        jac, omu = gru_partials(SIG, RC, C, XH[:T, :, Hid:])  # dh/dg (T, B, 3, D), dh/dh_in directly
        jac_, omu_ = jac.unbind(0), omu.unbind(0)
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


def imagine_categorical(rssm, h, z, action, mode):
    """``RSSM.imagine`` for one-hot z: h (B, D), z (B, Z), action (B, H, A) -> {"h": (B, H, D), "z": (B, H, Z),
    "z_index": (B, H, S)}.

    The input layer is one embedding bag per step (z's hot rows and the action rows, weighted by a_t), and every
    step writes into the same buffers (fresh memory for each result would cost page faults at this size). With
    ``matmul_dtype`` bfloat16 the three matmuls of a step take bfloat16 operands (the state h, the norms, softmax
    and sampling stay float32)."""
    cfg = rssm.cfg
    B, H, A = action.shape
    S, K, Z, D, Hid = cfg.stoch, cfg.classes, cfg.z_size, cfg.deter, cfg.hidden
    dev, dt, lo = h.device, h.dtype, rssm.matmul_dtype
    low = lo != dt
    gru, n1 = rssm.cell(), rssm.img_in[1]
    p1, pn, p2 = rssm.prior_net[0][0], rssm.prior_net[0][1], rssm.prior_net[1]
    table = rssm.img_in[0].weight.t().contiguous()  # (Z + A, Hid)
    bag_idx = torch.empty(H + 1, B, S + A, dtype=torch.long, device=dev)  # step t's bags: z_{t-1}, actions
    bag_idx[:, :, S:] = torch.arange(Z, Z + A, device=dev)
    bag_idx[0, :, :S] = latent.one_hot_index(z, S, K)
    bag_w = torch.cat([h.new_ones(H, B, S), action.transpose(0, 1).to(dt)], -1).contiguous()
    bag_offsets = torch.arange(0, B * (S + A), S + A, device=dev)
    offsets = latent.class_offsets(S, K, dev)
    uniform = None if mode else latent.uniforms((H, B, S), h)  # the stream ``latent.sample`` draws
    Wg_t, p1_t, p2_t = (w.to(lo).contiguous() for w in (gru.weight_t, p1.weight.t(), p2.weight.t()))
    x1, g, sig, c, q1, y, logits = (h.new_empty(B, n) for n in (Hid, 3 * D, 3 * D, D, Hid, Hid, Z))
    xh = h.new_empty(B, Hid + D, dtype=lo)  # the GRU's input [x1, h_{t-1}] as the matmul takes it
    xh[:, Hid:] = h
    g_lo, q1_lo, y_lo, logits_lo = (h.new_empty(B, n, dtype=lo) for n in (3 * D, Hid, Hid, Z)) if low else (
        g, q1, y, logits)
    probs, mixed, cdf = h.new_empty(B, S, K), h.new_empty(B, S, K), h.new_empty(B, S, K - 1)
    drawn = torch.empty(B, S, 1, dtype=torch.long, device=dev)
    hs = h.new_empty(B, H, D)
    drawn_to = bag_idx[:, :, :S]
    silu, native_ln, mm, bag = torch._C._nn.silu, torch.native_layer_norm, torch.mm, torch.embedding_bag
    probabilities, sample_index = latent.categorical_probs, latent.sample_index
    for t in range(H):
        x0 = bag(table, bag_idx[t].view(-1), bag_offsets, False, 0, False, bag_w[t].view(-1))[0]
        silu(native_ln(x0, (Hid,), n1.weight, n1.bias, n1.eps)[0], out=x1)
        xh[:, :Hid] = x1
        mm(xh, Wg_t, out=g_lo)
        if low:
            g.copy_(g_lo)
        h = gru.update(gru.gates(g)[0], h, sig, c, c, out=hs[:, t])
        xh[:, Hid:] = h
        mm(xh[:, Hid:], p1_t, out=q1_lo)
        if low:
            q1.copy_(q1_lo)
        silu(native_ln(q1, (Hid,), pn.weight, pn.bias, pn.eps)[0], out=y)
        if low:
            y_lo.copy_(y)
        mm(y_lo, p2_t, out=logits_lo)
        if low:
            logits.copy_(logits_lo)
        probabilities(logits.add_(p2.bias), S, K, cfg.unimix, softmax_out=probs, out=mixed)
        torch.add(sample_index(mixed, None if uniform is None else uniform[t], cdf, drawn), offsets,
                  out=drawn_to[t + 1])
    z_index = bag_idx[1:, :, :S].transpose(0, 1)  # (B, H, S)
    return {"h": hs, "z": latent.one_hot(z_index, Z, h), "z_index": z_index}
