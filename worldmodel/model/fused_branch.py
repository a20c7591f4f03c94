"""The anchored design's open-loop branch as one autograd Function with a hand-written backward (``fused_branch``):
the loop of ``anchored_loss.imagine_branch`` (its reference, ``AnchoredWorldModel.fused = False``), the same
arithmetic, the same draws from torch's generator, differing only in floating-point rounding
(tests/test_anchored.py holds them together).

Per step k of the branch (time-major inside; y1, y2 start as the measurements before the branch, then the
branch's own forecasts):

    lin_k  = lin_a_k + y1 W_y1^T + y2 W_y2^T                      (lin_a: the skip's action part and bias, outside)
    x_k    = silu(LN([z_{k-1}, a1_k, y1] W_in^T))                   the GRU's input
    h_k    = GRUCell([x_k, h_{k-1}] W_gru^T)
    z_k    = a one-hot sample of silu(LN(h_k W_p1^T)) W_p2^T + b_p2   (unimix; straight-through gradient)
    y^_k   = lin_k + s * head(h_k, a1_k)                            the forecast head: LN-SiLU layers, then Linear
                                                                    (s * symexp(head) with anchor_correction symexp)
    y2, y1 = y1, y^_k

As in fused.py's filtering kernel, the backward loop runs only what carries the gradient through time (a forecast
reaches the next two steps through the skip and the next step's input layer), with ATen's LayerNorm / SiLU /
softmax backward kernels, and every weight gradient is one matmul over all steps afterwards.

Shapes: B batch, n branch steps, M coordinates, A actions, D = deter, Hid = hidden, S = stoch, K = classes,
Z = S K.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from . import latent
from .gru import GRUCell, folded_bias
from .gru import partials as gru_partials
from .layers import LinearNormAct
from .world_model import symexp

aten = torch.ops.aten


def fused_branch(model, h0: torch.Tensor, z0: torch.Tensor, y1: torch.Tensor, y2: torch.Tensor,
                 lin_a: torch.Tensor, a1: torch.Tensor, mode: bool = False, z_grad: bool = True) -> torch.Tensor:
    """The branch's forecasts y^ (B, n, M) from the filtered h0 (B, D), z0 (B, Z) and the last two coordinates
    y1, y2 (B, M), under lin_a (B, n, M) (the skip's action terms and bias per step) and the actions a1 (B, n, A)
    each step sees; prior samples with uniforms from torch's generator, drawn at once (mode: the prior's modes).
    z_grad: straight-through gradients through the prior's samples and into z0 (False: the samples are inputs
    without gradient, and the backward skips the prior)."""
    cfg = model.cfg
    n = lin_a.shape[1]
    uniform = None if mode else latent.uniforms((n, h0.shape[0], cfg.stoch), h0)
    n1, gn, p1, pn, p2 = (model.img_in[1], model.gru_norm, model.prior_net[0][0], model.prior_net[0][1],
                          model.prior_net[1])
    head, head_eps = [], []
    for layer in model.forecast_head:
        if isinstance(layer, LinearNormAct):
            head += [layer[0].weight, layer[1].weight, layer[1].bias]
            head_eps.append(layer[1].eps)
        else:
            head += [layer.weight, layer.bias]
    M = model.M
    W_lin = model.lin.weight
    sizes = (cfg.stoch, cfg.classes, cfg.unimix, n1.eps, gn.eps, pn.eps, tuple(head_eps), z_grad,
             cfg.anchor_correction == "symexp")
    return _FusedBranch.apply(sizes, h0.contiguous(), z0.contiguous(), y1, y2, lin_a, a1, uniform,
                              model.img_in[0].weight, n1.weight, n1.bias, model.gru.weight, gn.weight, gn.bias,
                              p1.weight, pn.weight, pn.bias, p2.weight, p2.bias, W_lin[:, :M], W_lin[:, M:2 * M],
                              model.scale, *head)


class _FusedBranch(torch.autograd.Function):
    """The branch loop, forward and backward, for the inputs ``fused_branch`` prepares: sizes (S, K, unimix, the
    eps of the input, GRU and prior norms, the head's norms, z_grad, symexp), h0 (B, D), z0 (B, Z), y1, y2 (B, M),
    lin_a (B, n, M), a1 (B, n, A), uniform (n, B, S, 1), the parameters (W_y1, W_y2 the skip's blocks for
    y~_{t-1}, y~_{t-2}; scale s (M,); the head's [W, norm weight, norm bias] per layer, then [W, b]). Returns
    y^ (B, n, M).

    The input layer of steps k >= 1 is one embedding bag over the rows of W_in^T: z_{k-1}'s S hot rows (weight 1),
    then the action and coordinate rows weighted by a1_k and y1; step 0 takes the given z0 as a dense matrix (the
    filter's straight-through sample). The last step samples no z (it reaches nothing)."""

    @staticmethod
    def forward(ctx, sizes, h0, z0, y1, y2, lin_a, a1, uniform, W_in, n1_w, n1_b, W_gru, g_w, g_b, W_p1, np_w,
                np_b, W_p2, b_p2, W_y1, W_y2, scale, *head):
        S, K, unimix, eps1, eps_g, eps_p, head_eps, _, use_symexp = sizes
        B, n, M = lin_a.shape
        D, A, Hid, Z = h0.shape[-1], a1.shape[-1], W_in.shape[0], S * K
        L = len(head_eps)
        layers = [tuple(head[3 * i:3 * i + 3]) for i in range(L)]
        W_f, b_f = head[3 * L], head[3 * L + 1]
        dev = h0.device
        gru = GRUCell(W_gru, g_w, g_b, eps_g)
        Win_t, Wg_t, Wp1_t, Wp2_t = W_in.t().contiguous(), gru.weight_t, W_p1.t().contiguous(), W_p2.t().contiguous()
        Wy1_t, Wy2_t, Wf_t = W_y1.t().contiguous(), W_y2.t().contiguous(), W_f.t().contiguous()
        head_t = [W.t().contiguous() for W, _, _ in layers]
        new = h0.new_empty
        XIN = new(n, B, Z + A + M)  # [z_{k-1}, a1_k, y1_k]: the input layer's input (its weight gradient)
        XIN[0, :, :Z] = z0
        XIN[1:, :, :Z] = 0.0
        XIN[:, :, Z:Z + A] = a1.transpose(0, 1)
        XIN[0, :, Z + A:] = y1
        bag_idx = torch.empty(n, B, S + A + M, dtype=torch.long, device=dev)
        bag_idx[:, :, S:] = torch.arange(Z, Z + A + M, device=dev)
        bag_w = h0.new_ones(n, B, S + A + M)
        bag_w[:, :, S:] = XIN[:, :, Z:]
        bag_offsets = torch.arange(0, B * (S + A + M), S + A + M, device=dev)
        Y2 = new(n, B, M)
        Y2[0] = y2
        XH, G, SIG, RC, C, HS = (new(n, B, m) for m in (Hid + D, 3 * D, 3 * D, D, D, D))
        Q, QS, SM, MIX = new(n, B, Hid), new(n, B, Hid), new(n, B, S, K), new(B, S, K)
        F0 = new(n, B, D + A)  # the head's input [h_k, a1_k]
        F0[:, :, D:] = a1.transpose(0, 1)
        FP = [new(n, B, W.shape[0]) for W, _, _ in layers]  # each head layer's pre-norm and output
        FS = [new(n, B, W.shape[0]) for W, _, _ in layers]
        PRED, LOGITS = new(n, B, M), new(B, Z)
        OUT = new(n, B, M) if use_symexp else None  # the head's output g (symexp's derivative exp|g|)
        cdf, drawn = new(B, S, K - 1), torch.empty(B, S, 1, dtype=torch.long, device=dev)
        offsets = latent.class_offsets(S, K, dev)
        xin_, xin_z_, xin_y_, bag_i_, bag_z_, bag_w_, bag_y_, y2_ = (
            XIN.unbind(0), XIN[:, :, :Z].unbind(0), XIN[:, :, Z + A:].unbind(0), bag_idx.view(n, -1).unbind(0),
            bag_idx[:, :, :S].unbind(0), bag_w.view(n, -1).unbind(0), bag_w[:, :, S + A:].unbind(0), Y2.unbind(0))
        xh_, x1_, hin_, g_, sig_, rc_, c_, hs_ = (XH.unbind(0), XH[:, :, :Hid].unbind(0), XH[:, :, Hid:].unbind(0),
                                                  G.unbind(0), SIG.unbind(0), RC.unbind(0), C.unbind(0),
                                                  HS.unbind(0))
        q_, qs_, sm_, f0_, f0h_, pred_ = (Q.unbind(0), QS.unbind(0), SM.unbind(0), F0.unbind(0),
                                          F0[:, :, :D].unbind(0), PRED.unbind(0))
        fp_, fs_ = [x.unbind(0) for x in FP], [x.unbind(0) for x in FS]
        lin_a_ = lin_a.transpose(0, 1).unbind(0)
        saved = {k: [] for k in ("x0", "x0n", "m1", "r1", "m2", "r2", "qn", "m3", "r3")}
        head_saved = [([], [], []) for _ in range(L)]  # per layer: LN output, mean, rstd
        native_ln, silu, mm, addmm, bag = (torch.native_layer_norm, torch._C._nn.silu, torch.mm, torch.addmm,
                                           torch.embedding_bag)
        h, y1c, y2c = h0, y1, y2
        for k in range(n):
            lin = addmm(addmm(lin_a_[k], y1c, Wy1_t), y2c, Wy2_t)
            x0 = mm(xin_[0], Win_t) if k == 0 else bag(Win_t, bag_i_[k], bag_offsets, False, 0, False,
                                                       bag_w_[k])[0]
            x0n, m1, r1 = native_ln(x0, (Hid,), n1_w, n1_b, eps1)
            silu(x0n, out=x1_[k])
            hin_[k].copy_(h)
            gn, m2, r2 = gru.gates(mm(xh_[k], Wg_t, out=g_[k]))
            h = gru.update(gn, h, sig_[k], rc_[k], c_[k], out=hs_[k])
            f0h_[k].copy_(h)
            f = f0_[k]
            for i, ((_, w, b), e) in enumerate(zip(layers, head_eps)):
                fn, m, r = native_ln(mm(f, head_t[i], out=fp_[i][k]), (w.shape[0],), w, b, e)
                f = silu(fn, out=fs_[i][k])
                for lst, v in zip(head_saved[i], (fn, m, r)):
                    lst.append(v)
            if use_symexp:
                g_out = addmm(b_f, f, Wf_t, out=OUT[k])
                y_hat = torch.addcmul(lin, scale, symexp(g_out), out=pred_[k])
            else:
                y_hat = torch.addcmul(lin, scale, addmm(b_f, f, Wf_t), out=pred_[k])
            qn = m3 = r3 = None
            if k + 1 < n:  # z_k, the prior's sample, enters step k + 1
                qn, m3, r3 = native_ln(mm(h, Wp1_t, out=q_[k]), (Hid,), np_w, np_b, eps_p)
                addmm(b_p2, silu(qn, out=qs_[k]), Wp2_t, out=LOGITS)
                mixed = latent.categorical_probs(LOGITS, S, K, unimix, softmax_out=sm_[k], out=MIX)[1]
                rows = torch.add(latent.sample_index(mixed, None if uniform is None else uniform[k], cdf, drawn),
                                 offsets, out=bag_z_[k + 1])
                xin_z_[k + 1].scatter_(1, rows, 1.0)
                xin_y_[k + 1].copy_(y_hat)
                bag_y_[k + 1].copy_(y_hat)
                y2_[k + 1].copy_(y1c)
            for key, v in zip(saved, (x0, x0n, m1, r1, m2, r2, qn, m3, r3)):
                saved[key].append(v)
            y2c, y1c = y1c, y_hat
        Q[n - 1] = 0.0  # the last step's prior was not computed: its gradients are zero
        QS[n - 1] = 0.0
        ctx.sizes, ctx.saved, ctx.head_saved, ctx.out = sizes, saved, head_saved, OUT
        ctx.save_for_backward(XIN, Y2, XH, G, SIG, RC, C, HS, Q, QS, SM, F0, *FP, *FS, W_in, n1_w, n1_b, W_gru,
                              g_w, g_b, W_p1, np_w, np_b, W_p2, W_y1, W_y2, scale, *head)
        return PRED.transpose(0, 1).contiguous()

    @staticmethod
    @once_differentiable
    def backward(ctx, d_pred):
        S, K, unimix, eps1, eps_g, eps_p, head_eps, z_grad, use_symexp = ctx.sizes
        L = len(head_eps)
        saved = ctx.saved_tensors
        XIN, Y2, XH, G, SIG, RC, C, HS, Q, QS, SM, F0 = saved[:12]
        FP, FS = saved[12:12 + L], saved[12 + L:12 + 2 * L]
        (W_in, n1_w, n1_b, W_gru, g_w, g_b, W_p1, np_w, np_b, W_p2, W_y1, W_y2, scale) = saved[12 + 2 * L:25 + 2 * L]
        head = saved[25 + 2 * L:]
        layers = [tuple(head[3 * i:3 * i + 3]) for i in range(L)]
        W_f = head[3 * L]
        sv, hsv = ctx.saved, ctx.head_saved
        n, B, M = Y2.shape
        D, Hid = HS.shape[-1], XH.shape[-1] - HS.shape[-1]
        Z = S * K
        A = XIN.shape[-1] - Z - M
        N = n * B
        gb = folded_bias(g_b)
        new = Y2.new_empty
        jac, omu = gru_partials(SIG, RC, C, XH[:, :, Hid:])  # the GRU's partial derivatives, all steps at once
        jac_, omu_ = jac.unbind(0), omu.unbind(0)
        dP = d_pred.transpose(0, 1).unbind(0)
        carry = Y2.new_zeros(n + 2, B, M)  # extra gradient of y^_k at k + 2 (1: the given y1, 0: y2)
        carry_ = carry.unbind(0)
        DLIN, DOUT, DX0N, DGN, DQN, DLOG = (new(n, B, m) for m in (M, M, Hid, 3 * D, Hid, Z))
        DFN = [new(n, B, FP[i].shape[-1]) for i in range(L)]
        DQN[n - 1] = 0.0
        DLOG[n - 1] = 0.0
        dlin_, dout_, dx0n_, dgn_, dgn3_, dqn_, dlog_, dlog3_, sm_ = (
            DLIN.unbind(0), DOUT.unbind(0), DX0N.unbind(0), DGN.unbind(0), DGN.view(n, B, 3, D).unbind(0),
            DQN.unbind(0), DLOG.unbind(0), DLOG.view(n, B, S, K).unbind(0), SM.unbind(0))
        dfn_ = [x.unbind(0) for x in DFN]
        DX0, DG, DQ = [None] * n, [None] * n, [None] * n
        DFP = [[None] * n for _ in range(L)]
        ln_bwd, silu_bwd, sm_bwd = aten.native_layer_norm_backward, aten.silu_backward.grad_input, \
            torch._softmax_backward_data
        only_input = [True, False, False]
        mm, addmm, addcmul = torch.mm, torch.addmm, torch.addcmul
        dh_carry, dz_carry = Y2.new_zeros(B, D), None
        W_in_y = W_in[:, Z + A:].contiguous()
        slope = 1.0 - unimix
        for k in reversed(range(n)):
            dy = torch.add(dP[k], carry_[k + 2], out=dlin_[k])
            dout = torch.mul(dy, scale, out=dout_[k])
            if use_symexp:
                dout.mul_(ctx.out[k].abs().exp())
            df = mm(dout, W_f)
            for i in reversed(range(L)):
                W, w, b = layers[i]
                fn, m, rs = hsv[i][0][k], hsv[i][1][k], hsv[i][2][k]
                dfn = silu_bwd(df, fn, grad_input=dfn_[i][k])
                dpre = ln_bwd(dfn, FP[i][k], (W.shape[0],), m, rs, w, b, only_input)[0]
                DFP[i][k] = dpre
                df = mm(dpre, W)
            dh = df[:, :D].add(dh_carry)
            if dz_carry is not None:  # the prior's sample z_k entered step k + 1
                sm_bwd(dz_carry.view(B, S, K).mul(slope), sm_[k], -1, SM.dtype, grad_input=dlog3_[k])
                dqn = silu_bwd(mm(dlog_[k], W_p2), sv["qn"][k], grad_input=dqn_[k])
                dq = ln_bwd(dqn, Q[k], (Hid,), sv["m3"][k], sv["r3"][k], np_w, np_b, only_input)[0]
                DQ[k] = dq
                dh.addmm_(dq, W_p1)
            torch.mul(dh.unsqueeze(1), jac_[k], out=dgn3_[k])
            dg = ln_bwd(dgn_[k], G[k], (3 * D,), sv["m2"][k], sv["r2"][k], g_w, gb, only_input)[0]
            DG[k] = dg
            dxh = mm(dg, W_gru)
            dh_carry = addcmul(dxh[:, Hid:], dh, omu_[k])
            dx0n = silu_bwd(dxh[:, :Hid], sv["x0n"][k], grad_input=dx0n_[k])
            dx0 = ln_bwd(dx0n, sv["x0"][k], (Hid,), sv["m1"][k], sv["r1"][k], n1_w, n1_b, only_input)[0]
            DX0[k] = dx0
            if z_grad:
                dxin = mm(dx0, W_in)
                dz_carry = dxin[:, :Z]
                dxin_y = dxin[:, Z + A:]
            else:  # only the fed-back forecast's part of the input layer
                dxin_y = mm(dx0, W_in_y)
            carry_[k + 1].add_(dxin_y).addmm_(dy, W_y1)
            carry_[k].addmm_(dy, W_y2)
        need = ctx.needs_input_grad
        flat = lambda x: x.reshape(N, -1)  # noqa: E731
        stk = lambda xs: torch.stack(xs).view(N, -1)  # noqa: E731
        ln_w = [False, True, True]
        DX0, DG = stk(DX0), stk(DG)
        dW_in = DX0.t() @ flat(XIN)
        _, dn1_w, dn1_b = ln_bwd(flat(DX0N), stk(sv["x0"]), (Hid,), stk(sv["m1"]), stk(sv["r1"]), n1_w, n1_b, ln_w)
        dW_gru = DG.t() @ flat(XH)
        _, dg_w, dg_b = ln_bwd(flat(DGN), flat(G), (3 * D,), stk(sv["m2"]), stk(sv["r2"]), g_w, gb, ln_w)
        if not z_grad:  # the prior got no gradient
            dW_p1 = dnp_w = dnp_b = dW_p2 = db_p2 = None
        elif n > 1:
            Nq = (n - 1) * B
            DQ = torch.stack(DQ[:-1]).view(Nq, Hid)
            dW_p1 = DQ.t() @ HS[:-1].reshape(Nq, D)
            _, dnp_w, dnp_b = ln_bwd(DQN[:-1].reshape(Nq, Hid), Q[:-1].reshape(Nq, Hid), (Hid,),
                                     torch.stack(sv["m3"][:-1]).view(Nq, 1), torch.stack(sv["r3"][:-1]).view(Nq, 1),
                                     np_w, np_b, ln_w)
        else:
            dW_p1, dnp_w, dnp_b = torch.zeros_like(W_p1), torch.zeros_like(np_w), torch.zeros_like(np_b)
        if z_grad:
            dW_p2, db_p2 = flat(DLOG).t() @ flat(QS), flat(DLOG).sum(0)
        d_head = []
        for i in range(L):
            W, w, b = layers[i]
            x_in = F0 if i == 0 else FS[i - 1]
            _, dw, db = ln_bwd(flat(DFN[i]), flat(FP[i]), (W.shape[0],), stk(hsv[i][1]), stk(hsv[i][2]), w, b,
                               ln_w)
            d_head += [stk(DFP[i]).t() @ flat(x_in), dw, db]
        d_head += [flat(DOUT).t() @ flat(FS[L - 1] if L else F0), flat(DOUT).sum(0)]
        dW_y1 = flat(DLIN).t() @ flat(XIN[:, :, Z + A:]) if need[19] else None
        dW_y2 = flat(DLIN).t() @ flat(Y2) if need[20] else None
        return (None, dh_carry, dz_carry, carry[1] if need[3] else None, carry[0] if need[4] else None,
                DLIN.transpose(0, 1) if need[5] else None, None, None, dW_in, dn1_w, dn1_b, dW_gru, dg_w, dg_b, dW_p1,
                dnp_w, dnp_b, dW_p2, db_p2, dW_y1, dW_y2, None, *d_head)
