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

* For categorical latents ``observe`` runs the whole time loop inside one autograd Function (``_FusedObserve``).
  Its forward writes every step's results into preallocated buffers; its backward loop computes only what carries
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

from .config import ModelConfig

aten = torch.ops.aten


def sg(x: torch.Tensor) -> torch.Tensor:
    """Stop-gradient."""
    return x.detach()


class LinearNormAct(nn.Sequential):
    def __init__(self, n_in: int, n_out: int):
        super().__init__(nn.Linear(n_in, n_out, bias=False), nn.LayerNorm(n_out), nn.SiLU())


def one_hot_index(z: torch.Tensor, stoch: int, classes: int) -> torch.Tensor:
    """Row indices (..., stoch) into a (stoch * classes, n) table of the hot class of every variable of a one-hot z
    (..., stoch * classes)."""
    offsets = torch.arange(0, stoch * classes, classes, device=z.device)
    return z.unflatten(-1, (stoch, classes)).argmax(-1) + offsets


def _bag(index: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Sum of the rows ``index`` (N, S) of ``table`` (rows, n) -> (N, n): a one-hot matrix times the table."""
    return F.embedding_bag(index, table, mode="sum")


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
        return self.prior_net(h)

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
            (cfg.stoch, cfg.classes, cfg.unimix, n1.eps, gn.eps, n3.eps), torch.is_grad_enabled())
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
        cost page faults at this size)."""
        cfg = self.cfg
        B, H, A = action.shape
        S, K, Z, D, Hid = cfg.stoch, cfg.classes, cfg.z_size, cfg.deter, cfg.hidden
        dev, dt = h.device, h.dtype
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
        Wgx_t, Wgh_t = gru.weight_t[:Hid], gru.weight_t[Hid:]
        p1_t, p2_t = p1.weight.t().contiguous(), p2.weight.t().contiguous()
        x1, g, sig_r, sig_u, c, q1, y, logits = (h.new_empty(B, n) for n in (Hid, 3 * D, D, D, D, Hid, Hid, Z))
        probs, mixed, cdf = h.new_empty(B, S, K), h.new_empty(B, S, K), h.new_empty(B, S, K - 1)
        drawn = torch.empty(B, S, 1, dtype=torch.long, device=dev)
        hs = h.new_empty(B, H, D)
        mixed_head, k_drawn, drawn_to = mixed[..., :-1], drawn.view(B, S), bag_idx[:, :, :S]
        silu, native_ln, mm, addmm, sigmoid, mul, lerp, softmax, bag = (
            torch._C._nn.silu, torch.native_layer_norm, torch.mm, torch.addmm, torch.sigmoid, torch.mul, torch.lerp,
            torch._softmax, torch.embedding_bag)
        for t in range(H):
            x0 = bag(table, bag_idx[t].view(-1), bag_offsets, False, 0, False, bag_w[t].view(-1))[0]
            silu(native_ln(x0, (Hid,), n1.weight, n1.bias, n1.eps)[0], out=x1)
            mm(x1, Wgx_t, out=g).addmm_(h, Wgh_t)
            gn = native_ln(g, (3 * D,), gru.norm_w, gru.norm_b, gn_eps)[0]
            sigmoid(gn[:, :D], out=sig_r)
            sigmoid(gn[:, 2 * D:], out=sig_u)
            h = lerp(h, mul(sig_r, gn[:, D:2 * D], out=c).tanh_(), sig_u, out=hs[:, t])
            silu(native_ln(mm(h, p1_t, out=q1), (Hid,), pn.weight, pn.bias, pn.eps)[0], out=y)
            softmax(addmm(p2.bias, y, p2_t, out=logits).view(B, S, K), -1, False, out=probs)
            lerp(probs, uniform_k, cfg.unimix, out=mixed)  # (1 - unimix) * probs + unimix / K
            if uniform is None:
                torch.add(mixed.argmax(-1), offsets, out=drawn_to[t + 1])
            else:  # as in ``sample``
                torch.searchsorted(torch.cumsum(mixed_head, -1, out=cdf), uniform[t], out=drawn)
                torch.add(k_drawn, offsets, out=drawn_to[t + 1])
        z_index = bag_idx[1:, :, :S].transpose(0, 1)  # (B, H, S)
        return {"h": hs, "z": h.new_zeros(B, H, Z).scatter_(-1, z_index, 1.0), "z_index": z_index}


# --- the fused GRU step and the fused categorical filtering loop ---------------------------------------------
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
    uniform (T, B, S, 1) or None, sizes, save (record for the backward).
    Returns h (B, T, D), post (B, T, P), z (B, T, Z) and z's hot rows (B, T, S). z is straight-through: its
    gradient goes to the probabilities, times 1 - unimix (the slope of the mixture).

    The backward loop runs only what carries the gradient through time: the GRU's gates enter as their partial
    derivatives dh_t/dg and dh_t/dh_{t-1}, computed for all steps at once before it, and the outside gradients
    (of h, post, z) enter as the bias of matmuls that run anyway; every weight gradient is one matmul over B x T.
    """

    @staticmethod
    def forward(ctx, embed, a_prev, z0, h_start, h_init, W_in, W_gru, g_w, g_b, n1_w, n1_b, W_post, n3_w, n3_b,
                W_po, b_po, keep, resets, uniform, sizes, save):
        S, K, unimix, eps1, eps2, eps3 = sizes
        B, T = embed.shape[:2]
        D, A, Z, Hid = h_start.shape[-1], a_prev.shape[-1], S * K, W_in.shape[0]
        P = W_po.shape[0]
        D2, D3 = 2 * D, 3 * D
        dev = embed.device
        gru = _GRUWeights(W_gru, g_w, g_b, D)
        W_z, W_a, W_ph, W_pe = W_in[:, :Z], W_in[:, Z:], W_post[:, :D], W_post[:, D:]
        table = W_in.t().contiguous()  # (Z + A, Hid): the one-hot rows, then the action rows
        Wg_t, Wph_t, Wpo_t = gru.weight_t, W_ph.t().contiguous(), W_po.t().contiguous()
        ep_ = F.linear(embed, W_pe).unbind(1)  # the embedding part of the posterior's first layer, all steps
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
        probs, mixed = SM.transpose(0, 1), MIX.transpose(0, 1)  # (B, T, S, K) views
        ctx.mark_non_differentiable(z_index, probs, mixed)
        return H_all.transpose(0, 1).contiguous(), POST.transpose(0, 1).contiguous(), z_seq, z_index, probs, mixed

    @staticmethod
    @once_differentiable
    def backward(ctx, d_h, d_post, d_z, *_):
        (XH, H_all, SIG, RC, C, G, P1, P1S, SM, z_seq, embed, a_prev, z0, keep, W_in, W_post, W_gru, W_po, n1_w,
         n1_b, n3_w, n3_b) = ctx.saved_tensors
        S, K, unimix, eps1, eps2, eps3 = ctx.sizes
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
        ext_ = torch.matmul(d_post, W_po).unbind(1)  # (B, Hid) per step: the outside gradient of post_t via W_po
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
        dW_po = d_post_all.t() @ st(P1S)
        db_po = d_post_all.sum(0)
        _, dn3_w, dn3_b = ln_bwd(st(DP1N), st(P1), (Hid,), st(m3_), st(r3_), n3_w, n3_b, [False, True, True])
        DP1 = torch.stack(DP1)  # (T, B, Hid): the gradient of the posterior's first matmul, h and e parts
        dW_post = torch.cat([DP1.view(N, Hid).t() @ H_all.view(N, D),
                             DP1.view(N, Hid).t() @ embed.transpose(0, 1).reshape(N, -1)], 1)
        d_embed = (DP1.view(N, Hid) @ W_pe).view(T, B, -1).transpose(0, 1) if ctx.needs_input_grad[0] else None
        _, dg_w, dg_b = ln_bwd(st(DGN), st(G), (D3,), st(m2_), st(r2_), g_w, g_b, [False, True, True])
        dW_gru = st(DG).t() @ XH[:T].view(N, Hid + D)
        _, dn1_w, dn1_b = ln_bwd(st(DX0N), st(x0_), (Hid,), st(m1_), st(r1_), n1_w, n1_b, [False, True, True])
        # the input layer: x0_t = z_{t-1} W_z^T + a_{t-1} W_a^T, for t >= 1 with keep_t on the z part (on a_prev
        # already); z_{-1} = z0 at t = 0
        DX0 = torch.stack(DX0)  # (T, B, Hid)
        dW_a = DX0.view(N, Hid).t() @ a_prev.transpose(0, 1).reshape(N, A)
        d_a = torch.matmul(DX0.transpose(0, 1), W_a) if ctx.needs_input_grad[1] else None
        dx0_z = DX0[1:].view(-1, Hid)
        if any(resets[1:]):
            dx0_z = dx0_z * keep[:, 1:].transpose(0, 1).reshape(-1, 1)
        dW_z = dx0_z.t() @ z_seq[:, :-1].transpose(0, 1).reshape(-1, Z)  # z_{t-1}, t >= 1
        d_z0 = None
        if z0 is not None:
            dW_z = dW_z.addmm_(DX0[0].t(), z0)
            d_z0 = DX0[0] @ W_z if ctx.needs_input_grad[2] else None
        return (d_embed, d_a, d_z0, dh, d_init, torch.cat([dW_z, dW_a], 1), dW_gru, dg_w, dg_b, dn1_w, dn1_b,
                dW_post, dn3_w, dn3_b, dW_po, db_po,
                None, None, None, None, None)
