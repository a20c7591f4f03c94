"""The Recurrent State-Space Model (DreamerV3): deterministic state h from a normalised GRU, stochastic state z.

    h_t = f(h_{t-1}, z_{t-1}, a_{t-1})          core: input layer, then a GRU with fused, normalised gates
    prior      p(z_t | h_t)                      the dynamics: what the model expects before seeing o_t
    posterior  q(z_t | h_t, e_t)                 the representation: e_t = encoder(o_t)

z is categorical (stoch variables x classes, one-hot samples, 1 % unimix, straight-through gradients),
Gaussian, or absent ('none': a deterministic latent predicted by the prior head, trained by squared error).
Only ``core`` and the posterior run inside the time loop; the prior head runs afterwards on all h at once.

Shapes: B batch, T time, D = deter, Z = flattened z, P = size of the distribution parameters, A = action size.
The action recorded at t is the one held from t to t+1, so h_t sees a_{t-1}.

Speed: every path computes the same model; the fast ones differ from the textbook per-step autograd loop only in
floating-point rounding (``RSSM.fused = False`` selects that plain loop for ``observe``, the reference).

* For categorical latents ``observe`` runs the whole time loop inside one autograd Function (``_FusedObserve`` in
  rssm_fused.py). Its forward writes every step's results into preallocated buffers; its backward loop computes only what carries
  the gradient through time, with ATen's own LayerNorm / SiLU / softmax backward kernels and the GRU's partial
  derivatives precomputed for all steps at once; every weight gradient is one matmul over B x T afterwards.
* What depends only on inputs known before the loop runs outside it, batched: the embedding part of the
  posterior's first layer, the uniforms of the samples (on the CPU the very numbers that drawing them step by step
  gives).
* A one-hot z times a matrix is a sum of ``stoch`` rows (``embedding_bag``); the action part of the input layer
  rides along as rows weighted by a_t. Matmuls with 16 rows use transposed, contiguous weight copies.
* The KL balancing terms come from one pass over both distributions (``categorical_kl_terms``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

from worldmodel.config import ModelConfig
from .fused import _FusedObserve, _GRUWeights, _gru_step

aten = torch.ops.aten


def sg(x: torch.Tensor) -> torch.Tensor:
    """Stop-gradient."""
    return x.detach()


class LinearNormAct(nn.Sequential):
    def __init__(self, n_in: int, n_out: int):
        super().__init__(nn.Linear(n_in, n_out, bias=False), nn.LayerNorm(n_out), nn.SiLU())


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


def one_hot_index(z: torch.Tensor, stoch: int, classes: int) -> torch.Tensor:
    """Row indices (..., stoch) into a (stoch * classes, n) table of the hot class of every variable of a one-hot z
    (..., stoch * classes)."""
    offsets = torch.arange(0, stoch * classes, classes, device=z.device)
    return z.unflatten(-1, (stoch, classes)).argmax(-1) + offsets


def _sample_index(mixed: torch.Tensor, uniform: torch.Tensor | None) -> torch.Tensor:
    """Class indices (..., S) of categorical probabilities (..., S, K): argmax (uniform None) or inverse-CDF sampling
    with one uniform (..., S, 1) per variable.

    The index is the number of CDF values below u, clipped to K - 1: ``searchsorted`` over the first K - 1 CDF values
    counts exactly that (and the last one never needs counting)."""
    if uniform is None:
        return mixed.argmax(-1)
    return torch.searchsorted(mixed[..., :-1].cumsum(-1), uniform).squeeze(-1)


def categorical_kl_terms(post: torch.Tensor, prior: torch.Tensor, cfg: ModelConfig, post_probs=None):
    """(KL(sg(q) || p), KL(q || sg(p))) (...,) of the unimix categoricals with logits post, prior (..., Z), summed over
    the latent variables: the KL balancing terms, computed once (``_CategoricalKL``). post_probs: the posterior's
    (softmax, unimix probabilities) (..., stoch, classes) where the filtering loop has them already."""
    sq, q = (None, None) if post_probs is None else post_probs
    return _CategoricalKL.apply(post, prior, cfg.stoch, cfg.classes, cfg.unimix, sq, q)


class _CategoricalKL(torch.autograd.Function):
    """KL(q || p) of q = (1 - m) softmax(post) + m / K and p likewise (m = unimix), twice: the first output sends its
    gradient only to the prior's logits, the second only to the posterior's.

    With d = log(q / p) and s_q, s_p the softmaxes: dKL/dpost = (1 - m) softmax_backward(d, s_q) (the + 1 of
    dKL/dq falls out of the softmax backward) and dKL/dprior = (1 - m) softmax_backward(-q / p, s_p).
    """

    @staticmethod
    def forward(ctx, post, prior, stoch, classes, unimix, sq=None, q=None):
        ctx.set_materialize_grads(False)
        uniform = post.new_full((), 1.0 / classes)
        if sq is None:
            sq = torch.softmax(post.unflatten(-1, (stoch, classes)), -1)
            q = torch.lerp(sq, uniform, unimix)
        sp = torch.softmax(prior.unflatten(-1, (stoch, classes)), -1)
        p = torch.lerp(sp, uniform, unimix)
        ratio = q / p
        d = torch.log(ratio)
        kl = torch.linalg.vecdot(q.flatten(-2), d.flatten(-2))
        ctx.unimix = unimix
        ctx.save_for_backward(sq, sp, ratio, d)
        return kl, kl.clone()

    @staticmethod
    @once_differentiable
    def backward(ctx, g_prior, g_post):
        sq, sp, ratio, d = ctx.saved_tensors
        slope = 1.0 - ctx.unimix
        d_post = d_prior = None
        if g_post is not None and ctx.needs_input_grad[0]:
            v = d * (g_post * slope)[..., None, None]
            d_post = aten._softmax_backward_data(v, sq, -1, sq.dtype).flatten(-2)
        if g_prior is not None and ctx.needs_input_grad[1]:
            v = ratio * (g_prior * -slope)[..., None, None]
            d_prior = aten._softmax_backward_data(v, sp, -1, sp.dtype).flatten(-2)
        return d_post, d_prior, None, None, None, None, None


class RSSM(nn.Module):
    fused = True
    """Categorical ``observe`` through ``_FusedObserve`` (False: the plain per-step autograd loop, the reference)."""
    matmul_dtype = torch.float32
    """Operand type of the matmuls outside the filtering loop and in categorical ``imagine`` (see
    ``WorldModel.set_precision``)."""

    def __init__(self, cfg: ModelConfig, embed: int, action: int):
        super().__init__()
        self.cfg = cfg
        D, H, Z = cfg.deter, cfg.hidden, cfg.z_size
        P = {"categorical": Z, "gaussian": 2 * Z, "none": Z}[cfg.stochastic]
        self.action_size = action
        self.img_in = LinearNormAct(Z + action, H)
        self.gru = nn.Linear(H + D, 3 * D, bias=False)
        self.gru_norm = nn.LayerNorm(3 * D)
        self.prior_net = nn.Sequential(LinearNormAct(D, H), nn.Linear(H, P))
        self.post_net = nn.Sequential(LinearNormAct(D + embed, H), nn.Linear(H, P))
        self.h0 = nn.Parameter(torch.zeros(D))

    # --- the step function, shared by observe and imagine -------------------------------------------------
    def core(self, h: torch.Tensor, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """h_t from h_{t-1} (B, D), z_{t-1} (B, Z), a_{t-1} (B, A). GRU update gate biased by -1 (keep h)."""
        return self._gru(self.img_in(torch.cat([z, a], -1)), h)

    def _gru(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        reset, cand, update = self.gru_norm(self.gru(torch.cat([x, h], -1))).chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * h

    def initial(self, batch: int) -> dict[str, torch.Tensor]:
        """The state before the first step: h = tanh(h0) (learned), z = 0. Shapes (B, D), (B, Z)."""
        h = torch.tanh(self.h0).expand(batch, -1)
        return {"h": h, "z": h.new_zeros(batch, self.cfg.z_size)}

    # --- distributions (these read only cfg and prior_net: TransformerDynamics shares them) ---------------
    def _categorical_probs(self, params: torch.Tensor) -> torch.Tensor:
        """(..., stoch * classes) logits -> (..., stoch, classes) probabilities with unimix."""
        cfg = self.cfg
        probs = torch.softmax(params.unflatten(-1, (cfg.stoch, cfg.classes)), -1)
        return (1.0 - cfg.unimix) * probs + cfg.unimix / cfg.classes

    def sample(self, params: torch.Tensor, mode: bool = False) -> torch.Tensor:
        """z (..., Z) from distribution parameters (..., P); categorical samples are straight-through one-hots."""
        kind = self.cfg.stochastic
        if kind == "categorical":
            probs = self._categorical_probs(params)
            # inverse-CDF sampling: one uniform per variable (much cheaper than torch.multinomial)
            u = None if mode else torch.rand(probs.shape[:-1] + (1,), dtype=probs.dtype, device=probs.device)
            index = _sample_index(probs, u)
            one_hot = torch.zeros_like(probs).scatter_(-1, index.unsqueeze(-1), 1.0)
            return (one_hot + probs - sg(probs)).flatten(-2)
        if kind == "gaussian":
            mean, std = self._gaussian(params)
            return mean if mode else mean + std * torch.randn_like(std)
        return torch.tanh(params)

    @staticmethod
    def _gaussian(params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw = params.chunk(2, -1)
        return mean, F.softplus(raw) + 0.1

    def kl(self, post: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        """KL(q || p) (...,) summed over the latent variables, for parameters (..., P).

        For 'none' it is 0.5 * ||z_q - z_p||^2, the squared prediction error of the deterministic latent.
        """
        kind = self.cfg.stochastic
        if kind == "categorical":
            to_prior, to_post = categorical_kl_terms(post, prior, self.cfg)
            return to_prior + (to_post - sg(to_post))  # the value once, the gradient to both sides
        if kind == "gaussian":
            (mq, sq), (mp, sp) = self._gaussian(post), self._gaussian(prior)
            return (torch.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5).sum(-1)
        return 0.5 * ((torch.tanh(post) - torch.tanh(prior)) ** 2).sum(-1)

    def prior(self, h: torch.Tensor) -> torch.Tensor:
        """Prior parameters (..., P) from h (..., D)."""
        return mlp_apply(self.prior_net, h, self.matmul_dtype)

    # --- filtering and imagination -----------------------------------------------------------------------
    def observe(self, embed: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor,
                state: dict[str, torch.Tensor] | None = None, mode: bool = False):
        """Filter a batch of sequences.

        embed (B, T, E), action (B, T, A) with a_t held from t to t+1, is_first (B, T) bool: the state resets
        there. state: where the previous chunk ended ({"h", "z", "a"}), or None for a fresh start.
        Returns (posterior {"h": (B, T, D), "z": (B, T, Z), "post": (B, T, P)}, prior parameters (B, T, P),
        final state). Categorical posteriors also carry "z_index" (B, T, stoch), the rows of z's hot classes
        (``one_hot_index``), and "post_probs", the posterior's softmax and unimix probabilities (B, T, stoch,
        classes) without gradient (for ``categorical_kl_terms``); ``WorldModel.observe`` takes both out.
        """
        B, T = embed.shape[:2]
        init = self.initial(B)
        if state is None:
            h, z, a = init["h"], init["z"], action.new_zeros(B, self.action_size)
        else:
            h, z, a = state["h"], state["z"], state["a"]
        resets = is_first.any(0).tolist()  # only steps where some sequence starts pay for the reset
        if state is None:
            resets[0] = False  # already at the initial state
        if self.cfg.stochastic == "categorical" and self.fused and T > 0:
            post = self._observe_fused(embed, action, is_first, resets, h, z, a, init["h"][0], mode)
        else:
            post = self._observe_loop(embed, action, is_first, resets, h, z, a, init["h"], mode)
        prior = self.prior(post["h"])
        last = {"h": post["h"][:, -1], "z": post["z"][:, -1], "a": action[:, -1]} if T > 0 else {"h": h, "z": z,
                                                                                                  "a": a}
        return post, prior, last

    def _observe_loop(self, embed, action, is_first, resets, h, z, a, init_h, mode):
        """The plain loop: one ``core``, posterior and sample per step, autograd all the way."""
        first = is_first.to(embed.dtype).unsqueeze(-1)
        hs, zs, posts = [], [], []
        for t in range(embed.shape[1]):
            if resets[t]:
                f = first[:, t]
                keep = 1.0 - f
                h, z, a = h * keep + init_h * f, z * keep, a * keep
            h = self.core(h, z, a)
            post = self.post_net(torch.cat([h, embed[:, t]], -1))
            z = self.sample(post, mode)
            a = action[:, t]
            hs.append(h)
            zs.append(z)
            posts.append(post)
        return {"h": torch.stack(hs, 1), "z": torch.stack(zs, 1), "post": torch.stack(posts, 1)}

    def _observe_fused(self, embed, action, is_first, resets, h, z, a, init_h, mode):
        """The categorical loop as one autograd Function; what depends only on the inputs is computed before it."""
        cfg = self.cfg
        keep = (~is_first).to(embed.dtype).unsqueeze(-1)  # (B, T, 1)
        # the actions a_{t-1} that step t sees (the state's a at t = 0), zeroed where a sequence restarts
        a_prev = torch.cat([a.unsqueeze(1).to(action.dtype), action[:, :-1]], 1)
        if any(resets):
            a_prev = a_prev * keep
        z0 = None  # z_{-1} of a given state (the initial z is zero)
        if z.requires_grad or bool(z.any()):
            z0 = z * keep[:, 0] if resets[0] else z
        uniform = None if mode else torch.rand(embed.shape[1], embed.shape[0], cfg.stoch, 1, dtype=embed.dtype,
                                               device=embed.device)
        n1, gn, n3, out = self.img_in[1], self.gru_norm, self.post_net[0][1], self.post_net[1]
        h_seq, post, z_seq, z_index, probs, mixed = _FusedObserve.apply(
            embed, a_prev, z0, h, init_h, self.img_in[0].weight, self.gru.weight, gn.weight, gn.bias, n1.weight,
            n1.bias, self.post_net[0][0].weight, n3.weight, n3.bias, out.weight, out.bias, keep, resets, uniform,
            (cfg.stoch, cfg.classes, cfg.unimix, n1.eps, gn.eps, n3.eps, self.matmul_dtype), torch.is_grad_enabled())
        return {"h": h_seq, "z": z_seq, "post": post, "z_index": z_index, "post_probs": (probs, mixed)}

    @torch.no_grad()
    def imagine(self, state: dict[str, torch.Tensor], action: torch.Tensor, mode: bool = False):
        """Roll the prior forward without observations.

        state: {"h": (B, D), "z": (B, Z)} at step t (e.g. the last posterior). action (B, H, A): a_t .. a_{t+H-1}.
        Returns {"h": (B, H, D), "z": (B, H, Z)} for steps t+1 .. t+H (categorical: also "z_index" (B, H, stoch),
        the rows of the hot classes, see ``one_hot_index``).
        """
        if self.cfg.stochastic == "categorical":
            return self._imagine_categorical(state["h"], state["z"], action, mode)
        cfg = self.cfg
        h, z = state["h"], state["z"]
        W = self.img_in[0].weight  # (Hid, Z + A)
        W_z, W_a = W[:, :cfg.z_size], W[:, cfg.z_size:]
        gru = _GRUWeights(self.gru.weight, self.gru_norm.weight, self.gru_norm.bias, cfg.deter)
        n1 = self.img_in[1]
        xa = F.linear(action, W_a).transpose(0, 1)  # (H, B, Hid): the action part, all steps at once
        hs, zs = h.new_empty(action.shape[0], action.shape[1], cfg.deter), []
        for t in range(action.shape[1]):
            x = F.silu(F.layer_norm(torch.addmm(xa[t], z, W_z.t()), n1.normalized_shape, n1.weight, n1.bias, n1.eps))
            h = _gru_step(gru, x, h, self.gru_norm.eps, out=hs[:, t])
            z = self.sample(self.prior(h), mode)
            zs.append(z)
        return {"h": hs, "z": torch.stack(zs, 1)}

    def _imagine_categorical(self, h, z, action, mode):
        """``imagine`` for one-hot z: the input layer is one embedding bag per step (z's hot rows and the action
        rows, weighted by a_t), and every step writes into the same buffers (fresh memory for each result would
        cost page faults at this size). With ``matmul_dtype`` bfloat16 the three matmuls of a step take bfloat16
        operands (the state h, the norms, softmax and sampling stay float32)."""
        cfg = self.cfg
        B, H, A = action.shape
        S, K, Z, D, Hid = cfg.stoch, cfg.classes, cfg.z_size, cfg.deter, cfg.hidden
        dev, dt, lo = h.device, h.dtype, self.matmul_dtype
        low = lo != dt
        gru = _GRUWeights(self.gru.weight, self.gru_norm.weight, self.gru_norm.bias, D)
        n1, gn_eps = self.img_in[1], self.gru_norm.eps
        p1, pn, p2 = self.prior_net[0][0], self.prior_net[0][1], self.prior_net[1]
        table = self.img_in[0].weight.t().contiguous()  # (Z + A, Hid)
        bag_idx = torch.empty(H + 1, B, S + A, dtype=torch.long, device=dev)  # step t's bags: z_{t-1}, actions
        bag_idx[:, :, S:] = torch.arange(Z, Z + A, device=dev)
        bag_idx[0, :, :S] = one_hot_index(z, S, K)
        bag_w = torch.cat([h.new_ones(H, B, S), action.transpose(0, 1).to(dt)], -1).contiguous()
        bag_offsets = torch.arange(0, B * (S + A), S + A, device=dev)
        offsets = torch.arange(0, Z, K, device=dev)
        uniform = None if mode else torch.rand(H, B, S, 1, dtype=dt, device=dev)  # the stream ``sample`` draws
        uniform_k = h.new_full((), 1.0 / K)
        Wg_t, p1_t, p2_t = (w.to(lo).contiguous() for w in (gru.weight_t, p1.weight.t(), p2.weight.t()))
        x1, g, sig_r, sig_u, c, q1, y, logits = (h.new_empty(B, n) for n in (Hid, 3 * D, D, D, D, Hid, Hid, Z))
        xh = h.new_empty(B, Hid + D, dtype=lo)  # the GRU's input [x1, h_{t-1}] as the matmul takes it
        xh[:, Hid:] = h
        g_lo, q1_lo, y_lo, logits_lo = (h.new_empty(B, n, dtype=lo) for n in (3 * D, Hid, Hid, Z)) if low else (
            g, q1, y, logits)
        probs, mixed, cdf = h.new_empty(B, S, K), h.new_empty(B, S, K), h.new_empty(B, S, K - 1)
        drawn = torch.empty(B, S, 1, dtype=torch.long, device=dev)
        hs = h.new_empty(B, H, D)
        mixed_head, k_drawn, drawn_to = mixed[..., :-1], drawn.view(B, S), bag_idx[:, :, :S]
        silu, native_ln, mm, sigmoid, mul, lerp, softmax, bag = (
            torch._C._nn.silu, torch.native_layer_norm, torch.mm, torch.sigmoid, torch.mul, torch.lerp,
            torch._softmax, torch.embedding_bag)
        for t in range(H):
            x0 = bag(table, bag_idx[t].view(-1), bag_offsets, False, 0, False, bag_w[t].view(-1))[0]
            silu(native_ln(x0, (Hid,), n1.weight, n1.bias, n1.eps)[0], out=x1)
            xh[:, :Hid] = x1
            mm(xh, Wg_t, out=g_lo)
            if low:
                g.copy_(g_lo)
            gn = native_ln(g, (3 * D,), gru.norm_w, gru.norm_b, gn_eps)[0]
            sigmoid(gn[:, :D], out=sig_r)
            sigmoid(gn[:, 2 * D:], out=sig_u)
            h = lerp(h, mul(sig_r, gn[:, D:2 * D], out=c).tanh_(), sig_u, out=hs[:, t])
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
            softmax(logits.add_(p2.bias).view(B, S, K), -1, False, out=probs)
            lerp(probs, uniform_k, cfg.unimix, out=mixed)  # (1 - unimix) * probs + unimix / K
            if uniform is None:
                torch.add(mixed.argmax(-1), offsets, out=drawn_to[t + 1])
            else:  # as in ``sample``
                torch.searchsorted(torch.cumsum(mixed_head, -1, out=cdf), uniform[t], out=drawn)
                torch.add(k_drawn, offsets, out=drawn_to[t + 1])
        z_index = bag_idx[1:, :, :S].transpose(0, 1)  # (B, H, S)
        return {"h": hs, "z": h.new_zeros(B, H, Z).scatter_(-1, z_index, 1.0), "z_index": z_index}
