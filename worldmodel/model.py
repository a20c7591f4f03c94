"""The world model: encoder -> latent dynamics (RSSM or transformer) -> decoders per channel group, reward and
continue heads.

Observations and actions enter in physical units and are normalised with the training split's statistics (stored
as buffers, so they travel with the checkpoint); the encoder sees symlog of the normalised observation, and each
decoder predicts symlog of its normalised channel group. ``observe`` and ``imagine`` return predictions in
physical units again. Shapes: B batch, T time, H horizon, K samples, O observation size, A action size.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from .config import ModelConfig
from .rssm import RSSM, LinearNormAct


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


def mlp(n_in: int, n_out: int, layers: int, units: int) -> nn.Sequential:
    mods, n = [], n_in
    for _ in range(layers):
        mods.append(LinearNormAct(n, units))
        n = units
    mods.append(nn.Linear(n, n_out))
    return nn.Sequential(*mods)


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
    def __init__(self, cfg: ModelConfig, spec: DataSpec):
        super().__init__()
        self.cfg, self.spec = cfg, spec
        O, A = spec.obs_size, spec.action_size
        for name, size in (("obs_mean", O), ("obs_std", O), ("act_mean", A), ("act_std", A)):
            self.register_buffer(name, torch.zeros(size) if "mean" in name else torch.ones(size))
        self.encoder = mlp(O, cfg.embed, cfg.encoder_layers, cfg.encoder_units)
        if cfg.kind == "rssm":
            self.dynamics = RSSM(cfg, cfg.embed, A)
        else:
            from .transformer import TransformerDynamics

            self.dynamics = TransformerDynamics(cfg, cfg.embed, A)
        feat = cfg.deter + cfg.z_size
        out = 2 if cfg.obs_loss == "gaussian_nll" else 1
        self.decoders = nn.ModuleDict({name: mlp(feat, size * out, cfg.decoder_layers, cfg.decoder_units)
                                       for name, size in spec.obs_groups})
        self.reward_head = mlp(feat, 1, cfg.decoder_layers, cfg.decoder_units) if spec.has_reward else None
        self.cont_head = mlp(feat, 1, cfg.decoder_layers, cfg.decoder_units) if spec.has_continue else None

    def set_normalisation(self, obs_mean, obs_std, act_mean, act_std) -> None:
        for name, value in (("obs_mean", obs_mean), ("obs_std", obs_std), ("act_mean", act_mean),
                            ("act_std", act_std)):
            getattr(self, name).copy_(torch.as_tensor(value, dtype=torch.float32))

    def norm_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def norm_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.act_mean) / self.act_std

    def embed(self, obs: torch.Tensor) -> torch.Tensor:
        """e_t (..., E) from physical observations (..., O)."""
        return self.encoder(symlog(self.norm_obs(obs)))

    def features(self, h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return torch.cat([h, z], -1)

    def decode(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Raw decoder outputs per group (..., size or 2 * size), in symlog-normalised space."""
        return {name: dec(feat) for name, dec in self.decoders.items()}

    def to_physical(self, raw: dict[str, torch.Tensor]) -> torch.Tensor:
        """Decoder outputs -> predicted observations (..., O) in physical units (the mean for gaussian_nll)."""
        means = [raw[name][..., :size] for name, size in self.spec.obs_groups]
        return symexp(torch.cat(means, -1)) * self.obs_std + self.obs_mean

    def observe(self, obs: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor, state=None,
                mode: bool = False) -> dict:
        """Filter sequences: obs (B, T, O), action (B, T, A), is_first (B, T).

        Returns {"post": {"h", "z", "post"}, "prior": (B, T, P), "kl": (B, T) KL(posterior || prior) summed over
        the latent variables, "raw": decoder outputs, "pred": (B, T, O) reconstructions, "state": final state}.
        """
        post, prior, last = self.dynamics.observe(self.embed(obs), self.norm_action(action), is_first, state, mode)
        feat = self.features(post["h"], post["z"])
        raw = self.decode(feat)
        out = {"post": post, "prior": prior, "kl": self.dynamics.kl(post["post"], prior), "raw": raw,
               "pred": self.to_physical(raw), "state": last, "feat": feat}
        if self.reward_head is not None:
            out["reward"] = symexp(self.reward_head(feat).squeeze(-1))
        if self.cont_head is not None:
            out["cont_logit"] = self.cont_head(feat).squeeze(-1)
        return out

    @torch.no_grad()
    def imagine(self, start: dict[str, torch.Tensor], action: torch.Tensor, samples: int = 1,
                mode: bool = False) -> dict:
        """Roll the prior from ``start`` ({"h": (B, D), "z": (B, Z)}) under actions (B, H, A), K = samples times.

        Returns {"h": (K, B, H, D), "z": (K, B, H, Z), "obs": (K, B, H, O) decoded in physical units}.
        """
        B = action.shape[0]
        rep = {k: v.repeat(samples, *([1] * (v.dim() - 1))) for k, v in start.items()}
        traj = self.dynamics.imagine(rep, self.norm_action(action).repeat(samples, 1, 1), mode)
        obs = self.to_physical(self.decode(self.features(traj["h"], traj["z"])))
        return {k: v.unflatten(0, (samples, B)) for k, v in {**traj, "obs": obs}.items()}
