"""A causal transformer world model over the RSSM's latents (TWM / IRIS style), behind the same interface as RSSM.

    posterior  q(z_t | e_t)                      from the embedding alone (no recurrence)
    tokens     x_t = Linear([z_t, a_t])          one token per step
    h_t        = Transformer(s, x_0 .. x_{t-1})  causal; s is a learned start token at every episode start
    prior      p(z_t | h_t)                      the same head and distributions as the RSSM's

So the input at step t is u_t = s where the episode starts, else x_{t-1}, and h_t is the transformer's output
there: like the RSSM's, h_t has seen z_{t-1} and a_{t-1}, and the decoders and the loss are shared unchanged.

Attention is block-causal by segment (it never crosses an is_first) and windowed: at every layer a position sees
itself and at most ``transformer_context - 1`` earlier ones (a sliding window, as in Mistral). Positions enter as
learned per-head biases over the distance 0 .. context-1, not as absolute embeddings: distances are all a sliding
window needs, so a sequence computed in one pass, in chunks, or one step at a time from a cache gives the same h.

State (all batch-first, so WorldModel.imagine can repeat it): {"h": (B, D), "z": (B, Z), "a": (B, A) the last step,
"k", "v": (B, L, M, D) every layer's keys and values of the last M = context - 1 inputs (the KV cache), "valid":
(B, M) which of those lie in the current episode, "fresh": (B,) the next input is the start token}.

Shapes: B batch, T time, H horizon, D = deter (model width), Z = flattened z, P distribution parameters,
A action size, L layers, E embedding size.
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch import nn

from worldmodel.config import ModelConfig
from . import latent
from .layers import LinearNormAct, mlp_apply


class Block(nn.Module):
    """Pre-norm transformer layer: x + attention(norm(x)), then x + MLP(norm(x)) (4 D hidden units, SiLU)."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.SiLU(), nn.Linear(4 * width, width))

    def project(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Queries, keys, values (B, T, D) of the inputs x (B, T, D)."""
        return self.qkv(self.norm1(x)).chunk(3, -1)

    def attend(self, x: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
               mask: torch.Tensor) -> torch.Tensor:
        """The layer's output (B, T, D) for queries q (B, T, D) of x over keys / values (B, S, D); mask
        (B, heads, T, S) is added to the attention logits (-inf: not allowed)."""
        split = lambda t: t.unflatten(-1, (self.heads, -1)).transpose(1, 2)  # noqa: E731 - (B, heads, ., D/heads)
        a = F.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=mask.to(q.dtype))
        x = x + self.out(a.transpose(1, 2).flatten(-2))
        return x + self.mlp(self.norm2(x))


class TransformerDynamics(latent.Latent, nn.Module):
    matmul_dtype = torch.float32
    """Operand type of the prior head's matmuls (see ``WorldModel.set_precision``)."""

    def __init__(self, cfg: ModelConfig, embed: int, action: int):
        super().__init__()
        self.cfg = cfg
        D, Hid, Z, C, P = cfg.deter, cfg.hidden, cfg.z_size, cfg.transformer_context, latent.param_size(cfg)
        if C < 1:
            raise ValueError("transformer_context must be >= 1")
        self.action_size, self.context = action, C
        self.token = nn.Linear(Z + action, D)
        self.start = nn.Parameter(0.02 * torch.randn(D))
        self.rel_bias = nn.Parameter(torch.zeros(cfg.transformer_heads, C))  # (heads, distance)
        self.blocks = nn.ModuleList(Block(D, cfg.transformer_heads) for _ in range(cfg.transformer_layers))
        self.norm = nn.LayerNorm(D)
        self.prior_net = nn.Sequential(LinearNormAct(D, Hid), nn.Linear(Hid, P))
        self.post_net = nn.Sequential(LinearNormAct(embed, Hid), nn.Linear(Hid, P))

    def prior(self, h: torch.Tensor) -> torch.Tensor:
        """Prior parameters (..., P) from h (..., D)."""
        return mlp_apply(self.prior_net, h, self.matmul_dtype)

    # --- the transformer ---------------------------------------------------------------------------------
    def _run(self, u: torch.Tensor, k_hist: torch.Tensor, v_hist: torch.Tensor, hist_valid: torch.Tensor,
             first: torch.Tensor):
        """Run inputs u (B, T, D) after a cached history of M inputs.

        k_hist, v_hist (B, L, M, D): every layer's keys and values of the history; hist_valid (B, M): which of them
        belong to the episode that u continues; first (B, T) bool: an episode starts at that input.
        Returns (h (B, T, D), keys and values (B, L, M + T, D) of history and inputs, valid (B, M + T): which of
        those belong to the last input's episode).
        """
        B, T, _ = u.shape
        M, C = k_hist.shape[2], self.context
        seg_q = first.long().cumsum(1)  # (B, T) episode index of each input; the history's is 0
        seg_k = torch.cat([torch.where(hist_valid, 0, -1), seg_q], 1)  # (B, S); -1 matches nothing
        dist = (M + torch.arange(T, device=u.device))[:, None] - torch.arange(M + T, device=u.device)  # (T, S)
        allowed = (seg_k[:, None, :] == seg_q[:, :, None]) & (dist >= 0) & (dist < C)  # (B, T, S)
        mask = self.rel_bias[:, dist.clamp(0, C - 1)].unsqueeze(0)  # (1, heads, T, S)
        mask = mask.masked_fill(~allowed.unsqueeze(1), float("-inf"))
        x, ks, vs = u, [], []
        for layer, block in enumerate(self.blocks):
            q, k, v = block.project(x)
            ks.append(torch.cat([k_hist[:, layer], k], 1))
            vs.append(torch.cat([v_hist[:, layer], v], 1))
            x = block.attend(x, q, ks[-1], vs[-1], mask)
        return self.norm(x), torch.stack(ks, 1), torch.stack(vs, 1), seg_k == seg_q[:, -1:]

    def _inputs(self, z: torch.Tensor, a: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
        """Inputs u (..., D): the start token where first (...) is set, else the token of z (..., Z), a (..., A)."""
        return torch.where(first.unsqueeze(-1), self.start, self.token(torch.cat([z, a], -1)))

    def initial(self, batch: int) -> dict[str, torch.Tensor]:
        """The state before the first step: an empty history, the start token next; h = 0, z = 0."""
        D, M, L = self.cfg.deter, self.context - 1, len(self.blocks)
        p = self.start
        kv = p.new_zeros(batch, L, M, D)
        return {"h": p.new_zeros(batch, D), "z": p.new_zeros(batch, self.cfg.z_size),
                "a": p.new_zeros(batch, self.action_size), "k": kv, "v": kv.clone(),
                "valid": torch.zeros(batch, M, dtype=torch.bool, device=p.device),
                "fresh": torch.ones(batch, dtype=torch.bool, device=p.device)}

    # --- filtering and imagination -----------------------------------------------------------------------
    def observe(self, embed: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor,
                state: dict[str, torch.Tensor] | None = None, mode: bool = False):
        """Filter a batch of sequences, all steps in one pass.

        embed (B, T, E), action (B, T, A) with a_t held from t to t+1, is_first (B, T) bool: a new episode starts
        there. state: where the previous chunk ended (this method's last return value), or None for a fresh start.
        Returns (posterior {"h": (B, T, D), "z": (B, T, Z), "post": (B, T, P)}, prior parameters (B, T, P),
        final state, see the module docstring).
        """
        B, T = embed.shape[:2]
        state = self.initial(B) if state is None else state
        post = self.post_net(embed)
        z = self.sample(post, mode)  # (B, T, Z)
        first = is_first.bool().clone()
        first[:, 0] |= state["fresh"]
        prev_z = torch.cat([state["z"].unsqueeze(1), z[:, :-1]], 1)  # z_{t-1}, a_{t-1}
        prev_a = torch.cat([state["a"].unsqueeze(1).to(action.dtype), action[:, :-1]], 1)
        h, k, v, valid = self._run(self._inputs(prev_z, prev_a, first), state["k"], state["v"], state["valid"],
                                   first)
        M = self.context - 1
        last = {"h": h[:, -1], "z": z[:, -1], "a": action[:, -1], "k": k[:, :, k.shape[2] - M:],
                "v": v[:, :, v.shape[2] - M:], "valid": valid[:, valid.shape[1] - M:],
                "fresh": torch.zeros(B, dtype=torch.bool, device=embed.device)}
        return {"h": h, "z": z, "post": post}, self.prior(h), last

    @torch.no_grad()
    def imagine(self, state: dict[str, torch.Tensor], action: torch.Tensor, mode: bool = False,
                cache: bool = True):
        """Roll the prior forward without observations, continuing the sequence the state ends.

        state: observe's last state at step t (or an initial state). With only {"h", "z"} (no history) it warns
        and continues from an episode of one step. action (B, H, A): a_t .. a_{t+H-1}.
        cache: extend the KV cache by one input per step (O(H)); False recomputes all imagined inputs at every step
        (O(H^2)), for comparison: both give the same result.
        Returns {"h": (B, H, D), "z": (B, H, Z)} for steps t+1 .. t+H.
        """
        if "k" not in state:
            state = self._without_history(state)
        B, H = action.shape[:2]
        k, v, valid, z = state["k"], state["v"], state["valid"], state["z"]
        no = torch.zeros(B, 1, dtype=torch.bool, device=action.device)
        firsts = torch.cat([state["fresh"].view(B, 1), no.expand(B, H - 1)], 1)  # (B, H)
        hs, zs, us = [], [], []
        for i in range(H):
            us.append(self._inputs(z, action[:, i], firsts[:, i]))
            if cache:
                h, ks, vs, valid_all = self._run(us[-1].unsqueeze(1), k, v, valid, firsts[:, i:i + 1])
                k, v, valid = ks[:, :, 1:], vs[:, :, 1:], valid_all[:, 1:]  # the window moves on by one
            else:
                h = self._run(torch.stack(us, 1), k, v, valid, firsts[:, :i + 1])[0]
            h = h[:, -1]
            z = self.sample(self.prior(h), mode)
            hs.append(h)
            zs.append(z)
        return {"h": torch.stack(hs, 1), "z": torch.stack(zs, 1)}

    def _without_history(self, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A state for {"h", "z"} alone: an episode whose only input so far is the start token."""
        warnings.warn("TransformerDynamics.imagine: the state has no token history (pass observe's last state, "
                      "not just h and z); imagining as if the episode had started one step ago", stacklevel=4)
        B = state["z"].shape[0]
        init = self.initial(B)
        _, k, v, valid = self._run(self.start.expand(B, 1, -1), init["k"], init["v"], init["valid"],
                                   torch.ones(B, 1, dtype=torch.bool, device=self.start.device))
        M = self.context - 1
        return {**init, "h": state["h"], "z": state["z"], "k": k[:, :, k.shape[2] - M:],
                "v": v[:, :, v.shape[2] - M:], "valid": valid[:, valid.shape[1] - M:],
                "fresh": torch.zeros_like(init["fresh"])}
