"""The Recurrent State-Space Model (DreamerV3): deterministic state h from a normalised GRU, stochastic state z.

    h_t = f(h_{t-1}, z_{t-1}, a_{t-1})          core: input layer, then the GRU cell (gru.py)
    prior      p(z_t | h_t)                      the dynamics: what the model expects before seeing o_t
    posterior  q(z_t | h_t, e_t)                 the representation: e_t = encoder(o_t)

z is categorical, Gaussian or absent (latent.py: its distribution, samples and KL). Only ``core`` and the posterior
run inside the time loop; the prior head runs afterwards on all h at once.

Shapes: B batch, T time, D = deter, Z = flattened z, P = size of the distribution parameters, A = action size.
The action recorded at t is the one held from t to t+1, so h_t sees a_{t-1}.

Two implementations of one model: the plain per-step autograd loops here (``RSSM.fused = False``: the reference)
and, for categorical latents, the fast kernels of fused.py (the default), which differ from them only in
floating-point rounding (tests/test_fused.py holds them together).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from worldmodel.config import ModelConfig
from . import latent
from .fused import imagine_categorical, observe_categorical
from .gru import GRUCell
from .layers import LinearNormAct, mlp_apply


class RSSM(latent.Latent, nn.Module):
    fused = True
    """Categorical ``observe`` and ``imagine`` through fused.py's kernels (False: the plain per-step loops, the
    reference)."""
    matmul_dtype = torch.float32
    """Operand type of the matmuls outside the filtering loop and in categorical ``imagine`` (see
    ``WorldModel.set_precision``)."""

    def __init__(self, cfg: ModelConfig, embed: int, action: int):
        super().__init__()
        self.cfg = cfg
        D, H, Z, P = cfg.deter, cfg.hidden, cfg.z_size, latent.param_size(cfg)
        self.action_size = action
        self.img_in = LinearNormAct(Z + action, H)
        self.gru = nn.Linear(H + D, 3 * D, bias=False)
        self.gru_norm = nn.LayerNorm(3 * D)
        self.prior_net = nn.Sequential(LinearNormAct(D, H), nn.Linear(H, P))
        self.post_net = nn.Sequential(LinearNormAct(D + embed, H), nn.Linear(H, P))
        self.h0 = nn.Parameter(torch.zeros(D))

    # --- the step function, shared by observe and imagine -------------------------------------------------
    def cell(self) -> GRUCell:
        """The GRU cell of the current weights (differentiable where grad is enabled)."""
        return GRUCell(self.gru.weight, self.gru_norm.weight, self.gru_norm.bias, self.gru_norm.eps)

    def core(self, h: torch.Tensor, z: torch.Tensor, a: torch.Tensor, cell: GRUCell | None = None) -> torch.Tensor:
        """h_t (B, D) from h_{t-1} (B, D), z_{t-1} (B, Z), a_{t-1} (B, A); cell: ``self.cell()`` made once."""
        return (cell or self.cell())(self.img_in(torch.cat([z, a], -1)), h)

    def initial(self, batch: int) -> dict[str, torch.Tensor]:
        """The state before the first step: h = tanh(h0) (learned), z = 0. Shapes (B, D), (B, Z)."""
        h = torch.tanh(self.h0).expand(batch, -1)
        return {"h": h, "z": h.new_zeros(batch, self.cfg.z_size)}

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
        final state). Categorical posteriors of the fused path also carry "z_index" (B, T, stoch), the rows of
        z's hot classes (``latent.one_hot_index``), and "post_probs", the posterior's softmax and unimix
        probabilities (B, T, stoch, classes) without gradient (for ``latent.kl_terms``); ``WorldModel.observe``
        takes both out.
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
            post = observe_categorical(self, embed, action, is_first, resets, h, z, a, init["h"][0], mode)
        else:
            post = self._observe_loop(embed, action, is_first, resets, h, z, a, init["h"], mode)
        prior = self.prior(post["h"])
        last = {"h": post["h"][:, -1], "z": post["z"][:, -1], "a": action[:, -1]} if T > 0 else {"h": h, "z": z,
                                                                                                  "a": a}
        return post, prior, last

    def _observe_loop(self, embed, action, is_first, resets, h, z, a, init_h, mode):
        """The plain loop: one ``core``, posterior and sample per step, autograd all the way."""
        first = is_first.to(embed.dtype).unsqueeze(-1)
        cell = self.cell()
        hs, zs, posts = [], [], []
        for t in range(embed.shape[1]):
            if resets[t]:
                f = first[:, t]
                keep = 1.0 - f
                h, z, a = h * keep + init_h * f, z * keep, a * keep
            h = self.core(h, z, a, cell)
            post = self.post_net(torch.cat([h, embed[:, t]], -1))
            z = self.sample(post, mode)
            a = action[:, t]
            hs.append(h)
            zs.append(z)
            posts.append(post)
        return {"h": torch.stack(hs, 1), "z": torch.stack(zs, 1), "post": torch.stack(posts, 1)}

    @torch.no_grad()
    def imagine(self, state: dict[str, torch.Tensor], action: torch.Tensor, mode: bool = False):
        """Roll the prior forward without observations.

        state: {"h": (B, D), "z": (B, Z)} at step t (e.g. the last posterior). action (B, H, A): a_t .. a_{t+H-1}.
        Returns {"h": (B, H, D), "z": (B, H, Z)} for steps t+1 .. t+H (the fused categorical path: also "z_index"
        (B, H, stoch), the rows of the hot classes, see ``latent.one_hot_index``).
        """
        if self.cfg.stochastic == "categorical" and self.fused:
            return imagine_categorical(self, state["h"], state["z"], action, mode)
        cfg = self.cfg
        h, z = state["h"], state["z"]
        W = self.img_in[0].weight  # (Hid, Z + A)
        W_z, W_a = W[:, :cfg.z_size], W[:, cfg.z_size:]
        cell, n1 = self.cell(), self.img_in[1]
        xa = F.linear(action, W_a).transpose(0, 1)  # (H, B, Hid): the action part, all steps at once
        hs, zs = h.new_empty(action.shape[0], action.shape[1], cfg.deter), []
        for t in range(action.shape[1]):
            x = F.silu(F.layer_norm(torch.addmm(xa[t], z, W_z.t()), n1.normalized_shape, n1.weight, n1.bias, n1.eps))
            h = cell(x, h, out=hs[:, t])
            z = self.sample(self.prior(h), mode)
            zs.append(z)
        return {"h": hs, "z": torch.stack(zs, 1)}
