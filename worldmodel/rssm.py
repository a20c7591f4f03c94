"""The Recurrent State-Space Model (DreamerV3): deterministic state h from a normalised GRU, stochastic state z.

    h_t = f(h_{t-1}, z_{t-1}, a_{t-1})          core: input layer, then a GRU with fused, normalised gates
    prior      p(z_t | h_t)                      the dynamics: what the model expects before seeing o_t
    posterior  q(z_t | h_t, e_t)                 the representation: e_t = encoder(o_t)

z is categorical (stoch variables x classes, one-hot samples, 1 % unimix, straight-through gradients),
Gaussian, or absent ('none': a deterministic latent predicted by the prior head, trained by squared error).
Only ``core`` and the posterior run inside the time loop; the prior head runs afterwards on all h at once.

Shapes: B batch, T time, D = deter, Z = flattened z, P = size of the distribution parameters, A = action size.
The action recorded at t is the one held from t to t+1, so h_t sees a_{t-1}.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig


def sg(x: torch.Tensor) -> torch.Tensor:
    """Stop-gradient."""
    return x.detach()


class LinearNormAct(nn.Sequential):
    def __init__(self, n_in: int, n_out: int):
        super().__init__(nn.Linear(n_in, n_out, bias=False), nn.LayerNorm(n_out), nn.SiLU())


class RSSM(nn.Module):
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

    # --- distributions -----------------------------------------------------------------------------------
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
            if mode:
                index = probs.argmax(-1)
            else:  # inverse-CDF sampling: one uniform per variable (much cheaper than torch.multinomial)
                u = torch.rand(probs.shape[:-1] + (1,), dtype=probs.dtype, device=probs.device)
                index = (probs.cumsum(-1) < u).sum(-1).clamp_(max=self.cfg.classes - 1)
            one_hot = F.one_hot(index, self.cfg.classes).to(probs.dtype)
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
            q, p = self._categorical_probs(post), self._categorical_probs(prior)
            return (q * (q.log() - p.log())).sum((-2, -1))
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
        final state).
        """
        B, T = embed.shape[:2]
        init = self.initial(B)
        if state is None:
            h, z, a = init["h"], init["z"], action.new_zeros(B, self.action_size)
        else:
            h, z, a = state["h"], state["z"], state["a"]
        first = is_first.to(embed.dtype).unsqueeze(-1)
        resets = is_first.any(0).tolist()  # only steps where some sequence starts pay for the reset
        if state is None:
            resets[0] = False  # already at the initial state
        hs, zs, posts = [], [], []
        for t in range(T):
            if resets[t]:
                f = first[:, t]
                keep = 1.0 - f
                h, z, a = h * keep + init["h"] * f, z * keep, a * keep
            h = self.core(h, z, a)
            post = self.post_net(torch.cat([h, embed[:, t]], -1))
            z = self.sample(post, mode)
            a = action[:, t]
            hs.append(h)
            zs.append(z)
            posts.append(post)
        h_seq, z_seq = torch.stack(hs, 1), torch.stack(zs, 1)
        prior = self.prior(h_seq)
        return {"h": h_seq, "z": z_seq, "post": torch.stack(posts, 1)}, prior, {"h": h, "z": z, "a": a}

    @torch.no_grad()
    def imagine(self, state: dict[str, torch.Tensor], action: torch.Tensor, mode: bool = False):
        """Roll the prior forward without observations.

        state: {"h": (B, D), "z": (B, Z)} at step t (e.g. the last posterior). action (B, H, A): a_t .. a_{t+H-1}.
        Returns {"h": (B, H, D), "z": (B, H, Z)} for steps t+1 .. t+H.
        """
        h, z = state["h"], state["z"]
        W = self.img_in[0].weight  # (Hid, Z + A)
        W_z, W_a = W[:, : self.cfg.z_size], W[:, self.cfg.z_size:]
        hs, zs = [], []
        for t in range(action.shape[1]):
            h = self._core_fast(h, z, action[:, t], W_z, W_a)
            z = self.sample(self.prior(h), mode)
            hs.append(h)
            zs.append(z)
        return {"h": torch.stack(hs, 1), "z": torch.stack(zs, 1)}

    def _core_fast(self, h, z, a, W_z, W_a):
        """``core`` at inference: a one-hot z times a matrix is a sum of ``stoch`` rows of it."""
        cfg = self.cfg
        if cfg.stochastic == "categorical":
            index = z.unflatten(-1, (cfg.stoch, cfg.classes)).argmax(-1)  # (B, stoch)
            offsets = torch.arange(cfg.stoch, device=z.device) * cfg.classes
            x = F.embedding(index + offsets, W_z.t()).sum(1) + a @ W_a.t()
        else:
            x = z @ W_z.t() + a @ W_a.t()
        return self._gru(self.img_in[2](self.img_in[1](x)), h)
