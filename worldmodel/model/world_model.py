"""The world model: encoder -> latent dynamics (RSSM or transformer) -> decoders per channel group, reward and
continue heads.

Observations and actions enter in physical units and are normalised with the training split's statistics (stored
as buffers, so they travel with the checkpoint); the encoder sees symlog of the normalised observation, and each
decoder predicts symlog of its normalised channel group (``decoder_symlog``; or the normalised group itself, or
coefficients on a principal basis, ``decoder_basis``). ``observe`` and ``imagine`` return predictions in
physical units again. Shapes: B batch, T time, H horizon, K samples, O observation size, A action size.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
from torch import nn
from worldmodel.config import ModelConfig
from worldmodel.pca import principal_axes
from . import latent
from .fused import LatentLinear
from .layers import mlp, mlp_apply
from .precision import resolve_precision
from .rssm import RSSM


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


BASIS_MIN_COLUMNS = 32
"""With ``decoder_basis``, groups of at least this many columns (a spectrum) are decoded on a basis; narrower
ones (a channel of a few distinct sensors) column by column."""

_CHUNK = 4096
"""Rows per chunk when decoding without gradients: the intermediates stay small and in cache."""


def _on_latent(net: nn.Sequential, h: torch.Tensor, z: torch.Tensor, index: torch.Tensor | None,
               lo: torch.dtype = torch.float32) -> torch.Tensor:
    """``net(cat([h, z], -1))`` for an mlp whose first layer is a LinearNormAct.

    With ``index`` (..., S), the hot rows of a one-hot z, the first matmul is h @ W_h^T plus a sum of rows of W_z^T
    (no concatenation, no dense matmul over the one-hot part). Without gradients the rows go through in chunks,
    their matmuls with operands of type ``lo`` (bfloat16: see ``WorldModel.set_precision``).
    """
    lead, D = h.shape[:-1], h.shape[-1]
    h2, z2 = h.reshape(-1, D), z.reshape(-1, z.shape[-1])
    i2 = None if index is None else index.reshape(-1, index.shape[-1])
    W = net[0][0].weight if i2 is not None else None
    if torch.is_grad_enabled():
        if i2 is None:
            return mlp_apply(net, torch.cat([h, z], -1), lo)
        x = LatentLinear.apply(h2, z2, i2, W, lo)
        return mlp_apply(net, net[0][2](net[0][1](x)), lo, first=1).unflatten(0, lead)
    if i2 is not None:
        table, W_h = W[:, D:].t().contiguous(), W[:, :D].t().to(lo)
    out = None
    for start in range(0, h2.shape[0], _CHUNK):
        rows = slice(start, start + _CHUNK)
        if i2 is None:
            x = mlp_apply(net, torch.cat([h2[rows], z2[rows]], -1), lo)
        else:
            x0 = latent.bag(i2[rows], table)
            x0 = x0.addmm_(h2[rows], W_h) if lo == h.dtype else x0.add_(torch.mm(h2[rows].to(lo), W_h))
            x = mlp_apply(net, net[0][2](net[0][1](x0)), lo, first=1)
        if out is None:
            out = x.new_empty(h2.shape[0], x.shape[-1])
        out[rows] = x
    if out is None:  # no rows
        return net(torch.cat([h, z], -1))
    return out.unflatten(0, lead)


@dataclass(frozen=True)
class DataSpec:
    """What the model reads: observation groups (name, size) in column order, action size, extra targets."""

    obs_groups: tuple[tuple[str, int], ...]
    action_size: int
    has_reward: bool = False
    has_continue: bool = False

    @property
    def obs_size(self) -> int:
        return sum(n for _, n in self.obs_groups)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DataSpec":
        return cls(tuple((str(g), int(n)) for g, n in d["obs_groups"]), int(d["action_size"]),
                   bool(d["has_reward"]), bool(d["has_continue"]))


class WorldModel(nn.Module):
    design = "dreamer"

    def __init__(self, cfg: ModelConfig, spec: DataSpec):
        super().__init__()
        if cfg.design != self.design:  # this class is the dreamer design, whatever the config's default said
            cfg = replace(cfg, design=self.design)
        self.cfg, self.spec = cfg, spec
        self.matmul_dtype, self.precision = torch.float32, "float32"
        O, A = spec.obs_size, spec.action_size
        for name, size in (("obs_mean", O), ("obs_std", O), ("act_mean", A), ("act_std", A)):
            self.register_buffer(name, torch.zeros(size) if "mean" in name else torch.ones(size))
        self.encoder = mlp(O, cfg.embed, cfg.encoder_layers, cfg.encoder_units)
        if cfg.kind == "rssm":
            self.dynamics = RSSM(cfg, cfg.embed, A)
        else:
            from .transformer import TransformerDynamics

            self.dynamics = TransformerDynamics(cfg, cfg.embed, A)
        feat = cfg.deter + cfg.z_size + (A if cfg.decoder_action else 0)
        out = 2 if cfg.obs_loss == "gaussian_nll" else 1
        self.bases = tuple(name for name, size in spec.obs_groups
                           if cfg.decoder_basis and size >= max(BASIS_MIN_COLUMNS, cfg.decoder_basis + 1))
        """Groups decoded as coefficients on a principal basis (``fit_bases``)."""
        for name, size in spec.obs_groups:
            if name in self.bases:
                self.register_buffer(f"basis_{name}", torch.zeros(size, cfg.decoder_basis))
                self.register_buffer(f"center_{name}", torch.zeros(size))
        self.decoders = nn.ModuleDict({name: mlp(feat, self.decoded_size(name, size) * out, cfg.decoder_layers,
                                                 cfg.decoder_units) for name, size in spec.obs_groups})
        self.reward_head = mlp(feat, 1, cfg.decoder_layers, cfg.decoder_units) if spec.has_reward else None
        self.cont_head = mlp(feat, 1, cfg.decoder_layers, cfg.decoder_units) if spec.has_continue else None

    def set_precision(self, name: str, device: str | torch.device = "cpu") -> "WorldModel":
        """The operand type of the matmuls that run on many rows at once: encoder, decoders, heads, the prior on
        all steps, the weight gradients of the filtering loop, and every step of categorical ``imagine``.
        'float32' or 'bfloat16': mixed precision, faster matmuls on CPUs with AMX (bf16 tile units);
        weights, states, norms, softmax, sampling, KL and loss stay float32. The filtering loop's own per-step
        matmuls (batch-sized, latency-bound) stay float32. 'auto': see ``resolve_precision`` for ``device``;
        ``self.precision`` names the one chosen."""
        name = resolve_precision(name, device, self.cfg)
        self.precision = name
        self.matmul_dtype = getattr(torch, name)
        if hasattr(self.dynamics, "matmul_dtype"):
            self.dynamics.matmul_dtype = self.matmul_dtype
        return self

    def set_normalisation(self, obs_mean, obs_std, act_mean, act_std) -> None:
        for name, value in (("obs_mean", obs_mean), ("obs_std", obs_std), ("act_mean", act_mean),
                            ("act_std", act_std)):
            getattr(self, name).copy_(torch.as_tensor(value, dtype=torch.float32))

    def decoded_size(self, name: str, size: int) -> int:
        """What a group's decoder predicts: its ``size`` columns, or k basis coefficients."""
        return self.cfg.decoder_basis if name in self.bases else size

    def fit_bases(self, train_obs: list) -> None:
        """The principal basis of every group in ``bases``: the leading ``decoder_basis`` eigenvectors of the
        covariance of its normalised columns over the training runs ``train_obs`` ([(T, O)] physical; call
        ``set_normalisation`` first), and their mean (``principal_axes``: deterministic signs)."""
        import numpy as np

        start = 0
        for name, size in self.spec.obs_groups:
            if name in self.bases:
                cols = slice(start, start + size)
                mean, std = self.obs_mean[cols].double().cpu().numpy(), self.obs_std[cols].double().cpu().numpy()
                x = np.concatenate([(np.asarray(o, np.float64)[:, cols] - mean) / std for o in train_obs])
                center, _, v = principal_axes(x)
                v = v[:, :self.cfg.decoder_basis]
                getattr(self, f"basis_{name}").copy_(torch.as_tensor(v.copy(), dtype=torch.float32))
                getattr(self, f"center_{name}").copy_(torch.as_tensor(center, dtype=torch.float32))
            start += size

    def decoder_targets(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """What each decoder is trained to predict from physical observations (..., O): symlog of the normalised
        group, or a basis group's coefficients (normalised columns minus their center, onto the basis)."""
        target, out, start = self.norm_obs(obs), {}, 0
        for name, size in self.spec.obs_groups:
            y = target[..., start:start + size]
            if name in self.bases:
                out[name] = (y - getattr(self, f"center_{name}")) @ getattr(self, f"basis_{name}")
            else:
                out[name] = symlog(y) if self.cfg.decoder_symlog else y
            start += size
        return out

    def norm_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def norm_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.act_mean) / self.act_std

    def embed(self, obs: torch.Tensor) -> torch.Tensor:
        """e_t (..., E) from physical observations (..., O)."""
        return mlp_apply(self.encoder, symlog(self.norm_obs(obs)), self.matmul_dtype)

    def features(self, h: torch.Tensor, z: torch.Tensor, a_prev: torch.Tensor | None = None) -> torch.Tensor:
        """What the decoders read: [h, z], or with ``decoder_action`` [h, a_prev, z], a_prev (..., A) the
        normalised previous action."""
        return torch.cat([h, z], -1) if a_prev is None else torch.cat([h, a_prev.to(h.dtype), z], -1)

    def previous_action(self, action: torch.Tensor, is_first: torch.Tensor, state=None) -> torch.Tensor | None:
        """a_{t-1} (B, T, A) for every step of normalised actions (B, T, A) as the dynamics saw it: 0 where a
        sequence starts, the previous chunk's last action at t = 0 after ``state``; None without
        ``decoder_action``."""
        if not self.cfg.decoder_action:
            return None
        B = action.shape[0]
        before = state["a"] if state is not None and "a" in state else action.new_zeros(B, action.shape[-1])
        prev = torch.cat([before.unsqueeze(1).to(action.dtype), action[:, :-1]], 1)
        return prev * (~is_first).unsqueeze(-1).to(prev.dtype)

    def decode(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Raw decoder outputs per group (..., size or 2 * size), in symlog-normalised space."""
        return {name: dec(feat) for name, dec in self.decoders.items()}

    def _latent_index(self, traj: dict) -> torch.Tensor | None:
        """The hot rows (..., stoch) of a categorical z (one-hot samples), else None; takes "z_index" out of
        ``traj`` where the dynamics left it there."""
        index = traj.pop("z_index", None)
        if self.cfg.stochastic != "categorical" or self.cfg.decoder_layers < 1:
            return None
        return latent.one_hot_index(traj["z"].detach(), self.cfg.stoch, self.cfg.classes) if index is None else index

    def _decode_latent(self, h: torch.Tensor, z: torch.Tensor, index: torch.Tensor | None,
                       a_prev: torch.Tensor | None = None) -> dict:
        """``decode(features(h, z, a_prev))``, without the concatenation for one-hot z (``index``: its hot rows)."""
        if a_prev is not None:
            h = torch.cat([h, a_prev.to(h.dtype)], -1)
        return {name: _on_latent(dec, h, z, index, self.matmul_dtype) for name, dec in self.decoders.items()}

    def to_physical(self, raw: dict[str, torch.Tensor]) -> torch.Tensor:
        """Decoder outputs -> predicted observations (..., O) in physical units (the mean for gaussian_nll)."""
        means = []
        for name, size in self.spec.obs_groups:
            if name in self.bases:
                k = self.cfg.decoder_basis
                y = raw[name][..., :k] @ getattr(self, f"basis_{name}").t() + getattr(self, f"center_{name}")
                means.append(y)
            else:
                means.append(symexp(raw[name][..., :size]) if self.cfg.decoder_symlog else raw[name][..., :size])
        return torch.cat(means, -1) * self.obs_std + self.obs_mean

    def observe(self, obs: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor, state=None,
                mode: bool = False) -> dict:
        """Filter sequences: obs (B, T, O), action (B, T, A), is_first (B, T).

        Returns {"post": {"h", "z", "post"}, "prior": (B, T, P), "kl": (B, T) KL(posterior || prior) summed over
        the latent variables, "raw": decoder outputs, "pred": (B, T, O) reconstructions, "state": final state,
        "a_prev": (B, T, A) the normalised a_{t-1} the decoders read (None without ``decoder_action``),
        with a reward head "reward" (physical) and "reward_raw" (symlog space), with a continue head "cont_logit"};
        categorical latents: also "kl_terms", the KL balancing terms (KL(sg(q) || p), KL(q || sg(p))) that the
        loss uses (the same values as "kl", computed with it).
        """
        a_norm = self.norm_action(action)
        a_prev = self.previous_action(a_norm, is_first, state)
        post, prior, last = self.dynamics.observe(self.embed(obs), a_norm, is_first, state, mode)
        h, z = post["h"], post["z"]
        index = self._latent_index(post)
        post_probs = post.pop("post_probs", None)  # the posterior's (softmax, unimix) where the dynamics made them
        hd = h if a_prev is None else torch.cat([h, a_prev.to(h.dtype)], -1)  # what every head reads besides z
        raw = self._decode_latent(hd, z, index)
        out = {"post": post, "prior": prior, "raw": raw, "pred": self.to_physical(raw), "state": last,
               "a_prev": a_prev}
        if self.cfg.stochastic == "categorical":
            out["kl_terms"] = latent.kl_terms(post["post"], prior, self.cfg, post_probs)
            out["kl"] = latent.kl_of_terms(*out["kl_terms"])
        else:
            out["kl"] = latent.kl(post["post"], prior, self.cfg)
        if self.reward_head is not None:
            out["reward_raw"] = _on_latent(self.reward_head, hd, z, index, self.matmul_dtype).squeeze(-1)  # symlog
            out["reward"] = symexp(out["reward_raw"])
        if self.cont_head is not None:
            out["cont_logit"] = _on_latent(self.cont_head, hd, z, index, self.matmul_dtype).squeeze(-1)
        return out

    def prior(self, h: torch.Tensor) -> torch.Tensor:
        """Prior parameters (..., P) of z_t at h_t (..., D)."""
        return self.dynamics.prior(h)

    @torch.no_grad()
    def prior_predictive(self, h: torch.Tensor, a_prev: torch.Tensor | None, z: torch.Tensor,
                         forecast: torch.Tensor | None = None, rows: torch.Tensor | None = None):
        """Mean and variance (..., O), normalised units, of o_t before it was seen: K prior samples z (K, ..., Z)
        of z_t at h_t (..., D) decoded (with a_{t-1} (..., A) normalised where the decoders read it). rows
        (K, ..., S): a one-hot z's hot rows, for decoding by sums of weight rows. forecast: unused (the anchored
        design's)."""
        K = z.shape[0]
        hk = h.expand(K, *h.shape)
        ak = None if a_prev is None else a_prev.expand(K, *a_prev.shape)
        if rows is not None and self.cfg.decoder_layers >= 1 and self.matmul_dtype == torch.float32:
            raw = self._decode_latent(hk, z, rows, ak)  # a one-hot z: sums of weight rows, no dense matmul
        else:
            raw = self.decode(self.features(hk, z, ak))
        var, mean = torch.var_mean(self.norm_obs(self.to_physical(raw)), 0, unbiased=False)
        return mean, var

    def decode_prior(self, out: dict) -> dict[str, torch.Tensor]:
        """Decoder outputs of a prior sample z_t ~ p(z_t | h_t) at every step of ``observe``'s output (the raw
        outputs, as ``out["raw"]``), with gradients through the sample (straight-through) into the prior."""
        h = out["post"]["h"]
        z = self.dynamics.sample(out["prior"])
        index = self._latent_index({"z": z})
        return self._decode_latent(h, z, index, out["a_prev"])

    @torch.no_grad()
    def imagine(self, start: dict[str, torch.Tensor], action: torch.Tensor, samples: int = 1,
                mode: bool = False) -> dict:
        """Roll the prior from ``start`` (observe's final "state": {"h": (B, D), "z": (B, Z), ...}; the transformer
        keeps its attention history there too) under actions (B, H, A), K = samples times.

        Returns {"h": (K, B, H, D), "z": (K, B, H, Z), "obs": (K, B, H, O) decoded in physical units}.
        """
        B = action.shape[0]
        rep = {k: v.repeat(samples, *([1] * (v.dim() - 1))) for k, v in start.items()}
        a_norm = self.norm_action(action).repeat(samples, 1, 1)
        traj = self.dynamics.imagine(rep, a_norm, mode)
        index = self._latent_index(traj)
        # imagined step t+k was formed from a_{t+k-1}, the k-th action given
        obs = self.to_physical(self._decode_latent(traj["h"], traj["z"], index,
                                                   a_norm if self.cfg.decoder_action else None))
        return {k: v.unflatten(0, (samples, B)) for k, v in {**traj, "obs": obs}.items()}
