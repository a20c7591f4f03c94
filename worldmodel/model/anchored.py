"""The anchored world model: an RSSM whose forecast starts from what was measured (``ModelConfig.design``
'anchored', the default; 'dreamer' is DreamerV3's world model, ``world_model.WorldModel``).

Coordinates. An observation o (..., O), physical units, becomes y (..., M): every channel group's normalised columns,
or for a group of at least ``BASIS_MIN_COLUMNS`` columns (a spectrum) its ``anchor_basis`` leading principal
components on the training split. Everything below lives in these coordinates; ``physical`` maps back.

The step (the action recorded at t is held from t to t + 1, so step t sees a_{t-1}):

    lin_t      = Theta^T [y~_{t-1}, y~_{t-2}, a_{t-1}, a_{t-2}, 1]      linear skip: ARX(2, 2), fitted at set-up
    h_t        = GRU(h_{t-1}, [z_{t-1}, a_{t-1}, y~_{t-1}])              the last observation enters the recurrence
    y^_t       = lin_t + s * g(h_t, a_{t-1})                            the forecast of y_t: h_t's correction of lin_t
    prior      p(z_t | h_t)
    posterior  q(z_t | h_t, e_t),   e_t = enc(symlog y_t, symlog((y_t - lin_t) / s))
    recon_t    = y^_t + s * r(h_t, z_t, a_{t-1})                        the reconstruction: y^_t plus the innovation z_t carries

y~ is the measurement while filtering and the model's own forecast y^ while imagining (observation feedback, as
in DeepAR and SRNN); s (M,) is the scale of the linear skip's one-step residuals. ARX is the special case
g = 0 (the forecast heads start at zero), persistence the special case Theta = [I, 0, ...]. The stochastic state
z_t carries what o_t adds to the forecast (the innovation): it enters h_{t+1}, so imagined samples spread, and the
KL of posterior and prior is the per-step surprise the monitor and the Rerun rollout use.

At a reset (is_first) the recurrence starts from h = tanh(h0), z = 0 and y~_{-1} = y~_{-2} = y_0 (the first
observation stands for the unknown past), a_{-1} = a_{-2} = 0.

Shapes: B batch, T time, H horizon, K samples, O observation and A action size, M coordinates, D = deter,
Z = stoch x classes, P = Z distribution parameters.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from worldmodel.config import ModelConfig
from worldmodel.pca import principal_axes
from . import latent, skip
from .fused import LatentLinear, _FusedObserve
from .gru import GRUCell
from .layers import LinearNormAct, mlp
from .world_model import BASIS_MIN_COLUMNS, DataSpec, symexp, symlog

LOSS_BUCKETS = 8
"""Horizon buckets of the loss's running error scales: 0 the reconstruction, then horizons 1, 2-3, 4-7, ...,
64 and more (``horizon_bucket``)."""


def horizon_bucket(k: torch.Tensor) -> torch.Tensor:
    """The loss bucket of forecast horizons k >= 1 (long): 1 + floor(log2 k), at most LOSS_BUCKETS - 1."""
    return (1 + torch.floor(torch.log2(k.clamp(min=1).float()))).long().clamp(max=LOSS_BUCKETS - 1)


class AnchoredWorldModel(nn.Module):
    design = "anchored"
    fused = True
    """Filter through fused.py's kernel where there are no resets after step 0 (False: the plain loop, the
    reference: tests/test_anchored.py holds them together)."""

    def __init__(self, cfg: ModelConfig, spec: DataSpec):
        super().__init__()
        if cfg.stochastic != "categorical":
            raise ValueError("the anchored design has a categorical stochastic state")
        self.cfg, self.spec = cfg, spec
        self.matmul_dtype, self.precision = torch.float32, "float32"
        O, A = spec.obs_size, spec.action_size
        self.coordinate_groups = tuple((name, size, self.coordinates_of(size)) for name, size in spec.obs_groups)
        """(name, columns, coordinates) of every observation group."""
        M = sum(k for _, _, k in self.coordinate_groups)
        D, Hid, Z, E = cfg.deter, cfg.hidden, cfg.z_size, cfg.embed
        self.M, self.Z = M, Z
        for name, size in (("obs_mean", O), ("obs_std", O), ("act_mean", A), ("act_std", A)):
            self.register_buffer(name, torch.zeros(size) if "mean" in name else torch.ones(size))
        self.register_buffer("proj", torch.zeros(O, M))
        """Normalised columns minus ``center`` -> coordinates (block diagonal: identity, or a principal basis)."""
        self.register_buffer("center", torch.zeros(O))
        self.register_buffer("scale", torch.ones(M))
        """s: the scale of the linear skip's one-step residuals on the training split, per coordinate
        (``anchor_scale``)."""
        self.register_buffer("reading_weight", torch.ones(M))
        """Weight of each coordinate in the loss: 1 for a column, 1 / k for the k components of a wide group (one
        reading, a spectrum)."""
        self.register_buffer("loss_scale", torch.zeros(LOSS_BUCKETS, M))
        """The loss's running (exponential average) typical squared error per horizon bucket and coordinate
        (training state, saved with the model so that a resumed run continues it)."""
        self.register_buffer("loss_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("error_q90", torch.zeros(LOSS_BUCKETS, M))
        """The running 90 % quantile of the absolute errors per horizon bucket and coordinate (``error_growth``)."""
        self.lin = nn.Linear(2 * M + 2 * A, M)
        self.lin.requires_grad_(cfg.anchor_skip_trainable)
        self.img_in = LinearNormAct(Z + A + M, Hid)
        self.gru = nn.Linear(Hid + D, 3 * D, bias=False)
        self.gru_norm = nn.LayerNorm(3 * D)
        self.prior_net = nn.Sequential(LinearNormAct(D, Hid), nn.Linear(Hid, Z))
        self.post_net = nn.Sequential(LinearNormAct(D + E, Hid), nn.Linear(Hid, Z))
        self.encoder = mlp(2 * M, E, cfg.encoder_layers, cfg.encoder_units)
        self.forecast_head = mlp(D + A + (M if cfg.anchor_forecast_obs else 0), M, cfg.decoder_layers,
                                 cfg.decoder_units)
        self.innovation_head = mlp(D + Z + A, M, cfg.decoder_layers, cfg.decoder_units)
        for head in (self.forecast_head, self.innovation_head):  # start as the linear skip alone
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)
        feat = D + Z + A
        self.reward_head = mlp(feat, 1, cfg.decoder_layers, cfg.decoder_units) if spec.has_reward else None
        self.cont_head = mlp(feat, 1, cfg.decoder_layers, cfg.decoder_units) if spec.has_continue else None
        self.h0 = nn.Parameter(torch.zeros(D))

    def coordinates_of(self, size: int) -> int:
        """How many coordinates a group of ``size`` columns has: its columns, or ``anchor_basis`` components."""
        k = self.cfg.anchor_basis
        return k if k and size >= max(BASIS_MIN_COLUMNS, k + 1) else size

    # --- set-up from the training split -------------------------------------------------------------------
    def set_precision(self, name: str, device="cpu") -> "AnchoredWorldModel":
        """Matmul operands: float32 ('auto' resolves to it; bfloat16 is not implemented for this design)."""
        if name not in ("auto", "float32"):
            raise ValueError(f"precision {name!r}: the anchored design computes in float32 (use 'auto' or "
                             "'float32', or --design dreamer for bfloat16)")
        return self

    def set_normalisation(self, obs_mean, obs_std, act_mean, act_std) -> None:
        for name, value in (("obs_mean", obs_mean), ("obs_std", obs_std), ("act_mean", act_mean),
                            ("act_std", act_std)):
            getattr(self, name).copy_(torch.as_tensor(value, dtype=torch.float32))

    def prepare(self, train: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Fit what comes from the training split ([(obs (T, O), action (T, A))] physical; call
        ``set_normalisation`` first): the principal bases of wide groups, and the linear skip Theta by ridge least
        squares of y_t on [y_{t-1}, y_{t-2}, a_{t-1}, a_{t-2}, 1] over every step t >= 2 of every run (with
        ``anchor_skip_fit`` 'huber', reweighted from there: :mod:`.skip`), with s the scale of its
        residuals (``anchor_scale``: their standard deviation, or 1.4826 times their median absolute deviation),
        at least 1e-3: a coordinate the skip predicts exactly still gets a correction scale."""
        mean, std = self.obs_mean.double().cpu().numpy(), self.obs_std.double().cpu().numpy()
        proj, center = np.zeros((self.spec.obs_size, self.M)), np.zeros(self.spec.obs_size)
        weight = np.ones(self.M)
        col = m = 0
        for _, size, k in self.coordinate_groups:
            cols = slice(col, col + size)
            if k == size:
                proj[cols, m:m + k] = np.eye(size)
            else:  # a wide group is one reading: its coordinates share one unit of the loss
                x = np.concatenate([(np.asarray(o, np.float64)[:, cols] - mean[cols]) / std[cols] for o, _ in train])
                c, _, v = principal_axes(x)
                proj[cols, m:m + k], center[cols] = v[:, :k], c
                weight[m:m + k] = 1.0 / k
            col, m = col + size, m + k
        self.proj.copy_(torch.as_tensor(proj, dtype=torch.float32))
        self.center.copy_(torch.as_tensor(center, dtype=torch.float32))
        self.reading_weight.copy_(torch.as_tensor(weight, dtype=torch.float32))
        X, Y = [], []
        a_mean, a_std = self.act_mean.double().cpu().numpy(), self.act_std.double().cpu().numpy()
        for obs, act in train:
            if len(obs) < 3:
                continue
            y = self.coords(torch.as_tensor(np.asarray(obs, np.float32))).double().cpu().numpy()
            a = (np.asarray(act, np.float64) - a_mean) / a_std
            X.append(np.concatenate([y[1:-1], y[:-2], a[1:-1], a[:-2], np.ones((len(y) - 2, 1))], 1))
            Y.append(y[2:])
        if not X:
            raise ValueError("the anchored design needs training runs of at least 3 steps")
        theta, s = skip.fit(np.concatenate(X), np.concatenate(Y), self.cfg)
        self.lin.weight.data.copy_(torch.as_tensor(theta[:-1].T, dtype=torch.float32))
        self.lin.bias.data.copy_(torch.as_tensor(theta[-1], dtype=torch.float32))
        self.scale.copy_(torch.as_tensor(s, dtype=torch.float32))
        self.loss_scale.zero_()
        self.loss_updates.zero_()
        self.error_q90.zero_()

    # --- coordinates --------------------------------------------------------------------------------------
    def norm_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def norm_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.act_mean) / self.act_std

    def coords(self, obs: torch.Tensor) -> torch.Tensor:
        """y (..., M) of physical observations (..., O)."""
        return (self.norm_obs(obs) - self.center) @ self.proj

    def physical(self, y: torch.Tensor) -> torch.Tensor:
        """Physical observations (..., O) of coordinates y (..., M) (a basis group: its subspace)."""
        return (y @ self.proj.t() + self.center) * self.obs_std + self.obs_mean

    # --- the step's parts ----------------------------------------------------------------------------------
    def cell(self) -> GRUCell:
        return GRUCell(self.gru.weight, self.gru_norm.weight, self.gru_norm.bias, self.gru_norm.eps)

    def sample(self, logits: torch.Tensor, mode: bool = False) -> torch.Tensor:
        """A one-hot z (..., Z) of logits (..., Z), straight-through (``latent.sample_straight_through``)."""
        return latent.sample_straight_through(logits, self.cfg, mode)

    def linear(self, y1, y2, a1, a2) -> torch.Tensor:
        """lin_t (..., M) from y~_{t-1}, y~_{t-2} (..., M) and a_{t-1}, a_{t-2} (..., A) normalised."""
        return self.lin(torch.cat([y1, y2, a1, a2], -1))

    def core_input(self, z, a1, y1) -> torch.Tensor:
        """The GRU's input (..., Hid) from z_{t-1}, a_{t-1} and y~_{t-1}."""
        return self.img_in(torch.cat([z, a1, y1], -1))

    def embed(self, y: torch.Tensor, lin: torch.Tensor) -> torch.Tensor:
        """e_t (..., E): the measurement and its innovation over the linear skip."""
        return self.encoder(torch.cat([symlog(y), symlog((y - lin) / self.scale)], -1))

    def forecast(self, h, a1, lin, y1) -> torch.Tensor:
        """y^_t (..., M) = lin_t + s g(h_t, a_{t-1}) (``anchor_correction`` 'symexp': s symexp(g);
        ``anchor_forecast_obs``: g also reads y~_{t-1})."""
        return lin + self.correction(self.forecast_head(self.head_input(h, a1, y1)))

    def head_input(self, h, a1, y1) -> torch.Tensor:
        """The forecast head's input: [h_t, a_{t-1}], with ``anchor_forecast_obs`` [h_t, a_{t-1}, y~_{t-1}]."""
        return torch.cat([h, a1, y1] if self.cfg.anchor_forecast_obs else [h, a1], -1)

    def correction(self, g: torch.Tensor) -> torch.Tensor:
        """The forecast head's output g (..., M) as the correction of the skip: s g, or s symexp(g)."""
        return self.scale * (symexp(g) if self.cfg.anchor_correction == "symexp" else g)

    def innovation(self, h, z, a1) -> torch.Tensor:
        """s r(h_t, z_t, a_{t-1}) (..., M): what z_t adds to the forecast. The first layer takes the one-hot z as
        a sum of its hot rows (``fused.LatentLinear``: no dense matmul over the one-hot part)."""
        net = self.innovation_head
        if len(net) < 2:
            return self.scale * net(torch.cat([h, z, a1], -1))
        D, Z = h.shape[-1], self.Z
        W = net[0][0].weight  # (U, D + Z + A), its columns reordered as [h, a1 | z]
        W_haz = torch.cat([W[:, :D], W[:, D + Z:], W[:, D:D + Z]], 1)
        lead = h.shape[:-1]
        ha = torch.cat([h, a1], -1).reshape(-1, D + a1.shape[-1])
        z2 = z.reshape(-1, Z)
        index = latent.one_hot_index(z2.detach(), self.cfg.stoch, self.cfg.classes)
        x = LatentLinear.apply(ha, z2, index, W_haz, torch.float32)
        return self.scale * net[1:](net[0][2](net[0][1](x))).unflatten(0, lead)

    def prior(self, h: torch.Tensor) -> torch.Tensor:
        """Prior logits (..., Z) from h (..., D)."""
        return self.prior_net(h)

    def initial(self, y0: torch.Tensor) -> dict[str, torch.Tensor]:
        """The state before the first step of runs whose first observation is y0 (B, M)."""
        B = y0.shape[0]
        h = torch.tanh(self.h0).expand(B, -1)
        zero_a = y0.new_zeros(B, self.spec.action_size)
        return {"h": h, "z": y0.new_zeros(B, self.Z), "y1": y0, "y2": y0, "a1": zero_a, "a2": zero_a}

    def _heads(self, h, z, a1) -> dict:
        out = {}
        feat = torch.cat([h, z, a1], -1)
        if self.reward_head is not None:
            out["reward_raw"] = self.reward_head(feat).squeeze(-1)
            out["reward"] = symexp(out["reward_raw"])
        if self.cont_head is not None:
            out["cont_logit"] = self.cont_head(feat).squeeze(-1)
        return out

    # --- filtering and imagination -------------------------------------------------------------------------
    def filter(self, y: torch.Tensor, a: torch.Tensor, is_first: torch.Tensor | None = None, state=None,
               mode: bool = False) -> dict:
        """Filter coordinates y (B, T, M) under normalised actions a (B, T, A): posterior samples, measurements fed
        back. is_first (B, T): resets (None: only where ``state`` is None, at step 0); state: where an earlier chunk
        ended. Returns {"h", "z", "post" (B, T, ...), "post_probs" (the posterior's softmax and unimix probabilities
        (B, T, S, K), or None), "inputs": {"y1", "y2", "a1", "a2" (B, T, ...): what every step read, "y", "a"},
        "lin" (B, T, M), "state"}.

        Without resets after step 0 the loop is fused.py's filtering kernel (one autograd Function with a
        hand-written backward; its action input here is [a_{t-1}, y~_{t-1}]); with them, the plain loop."""
        B, T = y.shape[:2]
        if T == 0:
            raise ValueError("filtering needs at least one step")
        st = self.initial(y[:, 0]) if state is None else state
        resets = is_first is not None and bool(is_first[:, 1:].any() or (state is not None and is_first[:, 0].any()))
        if resets or not self.fused:
            return self._filter_loop(y, a, is_first, st, mode)
        y1, y2, a1, a2 = st["y1"], st["y2"], st["a1"], st["a2"]
        Y1 = torch.cat([y1[:, None], y[:, :-1]], 1)
        Y2 = torch.cat([y2[:, None], y1[:, None], y[:, :-2]], 1)[:, :T]
        A1 = torch.cat([a1[:, None], a[:, :-1]], 1)
        A2 = torch.cat([a2[:, None], a1[:, None], a[:, :-2]], 1)[:, :T]
        L = self.linear(Y1, Y2, A1, A2)
        E = self.embed(y, L)
        cfg = self.cfg
        n1, gn, n3, out = self.img_in[1], self.gru_norm, self.post_net[0][1], self.post_net[1]
        keep = torch.ones(B, T, 1, dtype=y.dtype, device=y.device)
        z0 = None if state is None else st["z"]
        uniform = None if mode else latent.uniforms((T, B, cfg.stoch), y)
        H, P, Z, _, probs, mixed = _FusedObserve.apply(
            E, torch.cat([A1, Y1], -1), z0, st["h"].contiguous(), torch.tanh(self.h0), self.img_in[0].weight,
            self.gru.weight, gn.weight, gn.bias, n1.weight, n1.bias, self.post_net[0][0].weight, n3.weight, n3.bias,
            out.weight, out.bias, keep, [False] * T, uniform,
            (cfg.stoch, cfg.classes, cfg.unimix, n1.eps, gn.eps, n3.eps, torch.float32), torch.is_grad_enabled())
        return {"h": H, "z": Z, "post": P, "post_probs": (probs, mixed), "lin": L,
                "inputs": {"y1": Y1, "y2": Y2, "a1": A1, "a2": A2, "y": y, "a": a},
                "state": {"h": H[:, -1], "z": Z[:, -1], "y1": y[:, -1], "y2": y[:, -2] if T > 1 else y1,
                          "a1": a[:, -1], "a2": a[:, -2] if T > 1 else a1}}

    def _filter_loop(self, y, a, is_first, st, mode) -> dict:
        """``filter`` step by step, with resets where is_first (the reference the fused path is tested against)."""
        h, z, y1, y2, a1, a2 = st["h"], st["z"], st["y1"], st["y2"], st["a1"], st["a2"]
        cell = self.cell()
        init_h = torch.tanh(self.h0)
        rows = {k: [] for k in ("h", "z", "post", "lin", "y1", "y2", "a1", "a2")}
        for t in range(y.shape[1]):
            if is_first is not None and bool(is_first[:, t].any()):
                f = is_first[:, t].unsqueeze(-1)
                h, z = torch.where(f, init_h, h), torch.where(f, 0.0, z)
                y1, y2 = torch.where(f, y[:, t], y1), torch.where(f, y[:, t], y2)
                a1, a2 = torch.where(f, 0.0, a1), torch.where(f, 0.0, a2)
            lin = self.linear(y1, y2, a1, a2)
            h = cell(self.core_input(z, a1, y1), h)
            post = self.post_net(torch.cat([h, self.embed(y[:, t], lin)], -1))
            z = self.sample(post, mode)
            for k, v in (("h", h), ("z", z), ("post", post), ("lin", lin), ("y1", y1), ("y2", y2), ("a1", a1),
                         ("a2", a2)):
                rows[k].append(v)
            y2, y1, a2, a1 = y1, y[:, t], a1, a[:, t]
        R = {k: torch.stack(v, 1) for k, v in rows.items()}
        return {"h": R["h"], "z": R["z"], "post": R["post"], "post_probs": None, "lin": R["lin"],
                "inputs": {"y1": R["y1"], "y2": R["y2"], "a1": R["a1"], "a2": R["a2"], "y": y, "a": a},
                "state": {"h": h, "z": z, "y1": y1, "y2": y2, "a1": a1, "a2": a2}}

    def observe(self, obs: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor, state=None,
                mode: bool = False) -> dict:
        """Filter sequences: obs (B, T, O) physical, action (B, T, A), is_first (B, T); state: where an earlier
        chunk ended (or None).

        Returns {"post": {"h" (B, T, D), "z" (B, T, Z), "post" (B, T, P)}, "prior" (B, T, P), "kl" (B, T),
        "pred" (B, T, O) the reconstruction, "forecast" (B, T, O) the one-step forecast y^_t (o_t not yet seen),
        "y", "y_hat", "recon", "lin" (B, T, M) coordinates, "a_prev" (B, T, A) normalised a_{t-1}, "state",
        "inputs" (what every step read: y~_{t-1}, y~_{t-2}, a_{t-1}, a_{t-2}, and y_t, a_t; for ``state_after``)},
        plus "reward" / "cont_logit" where the model has those heads."""
        y, a = self.coords(obs), self.norm_action(action)
        f = self.filter(y, a, is_first, state, mode)
        H, Zs, P, A1 = f["h"], f["z"], f["post"], f["inputs"]["a1"]
        prior = self.prior(H)
        y_hat = self.forecast(H, A1, f["lin"], f["inputs"]["y1"])
        recon = y_hat + self.innovation(H, Zs, A1)
        kl_dyn, kl_rep = latent.kl_terms(P, prior, self.cfg, f["post_probs"])
        out = {"post": {"h": H, "z": Zs, "post": P}, "prior": prior, "kl_terms": (kl_dyn, kl_rep),
               "kl": latent.kl_of_terms(kl_dyn, kl_rep), "y": y, "y_hat": y_hat, "recon": recon, "lin": f["lin"],
               "pred": self.physical(recon), "forecast": self.physical(y_hat), "a_prev": A1, "state": f["state"],
               "inputs": f["inputs"]}
        out.update(self._heads(H, Zs, A1))
        return out

    def error_growth(self, horizon: int) -> np.ndarray:
        """(H, M): how much wider this model's errors are at horizons 1..H than at horizon 1, per coordinate: the
        ratio of the running 90 % quantiles of its absolute open-loop errors on the training split (``error_q90``,
        at least 1; a bucket never trained on takes the last one trained), 1 for an untrained model."""
        q = self.error_q90.double().cpu().numpy()
        seen = np.flatnonzero(q[1:].sum(1) > 0) + 1
        if not len(seen) or not (q[1] > 0).all():
            return np.ones((horizon, self.M))
        k = np.minimum(horizon_bucket(torch.arange(1, horizon + 1)).numpy(), seen.max())
        return np.maximum(q[k] / q[1], 1.0)

    def error_basis(self) -> np.ndarray:
        """(O, O) orthonormal, in normalised columns: the coordinates (``proj``'s columns) first, then a basis of
        what they leave out (a wide group's columns off its components). ``worldmodel evaluate`` sets its one-step
        noise's scale coordinate by coordinate in this basis: a spectrum's errors off normal operation lie along its
        leading component, whose second moment they would otherwise keep (three times too wide a typical error)."""
        P = self.proj.double().cpu().numpy()
        O, M = P.shape
        u = np.linalg.svd(np.eye(O) - P @ P.T)[0]  # a projector of rank O - M: its first O - M singular vectors
        return np.concatenate([P, u[:, :O - M]], 1)

    def grow_errors(self, noise: np.ndarray) -> np.ndarray:
        """Draws of the one-step error, noise (..., H, O) physical, grown to each horizon (``error_growth``): the
        part along each coordinate scaled by its ratio, the part of a wide group off its coordinates (the columns'
        white noise) left as it is. ``worldmodel evaluate`` adds them to the samples, whose own spread is far
        narrower than the forecast's error at long horizons. A spectrum's error grows along its leading
        components (the concentrations), so growing every column alike (by their mean) would leave its intervals
        too narrow there and too wide off them."""
        ratio = self.error_growth(noise.shape[-2]).astype(noise.dtype)  # (H, M)
        std = self.obs_std.cpu().numpy().astype(noise.dtype)
        P = self.proj.cpu().numpy().astype(noise.dtype)  # orthonormal columns: noise = P c + the rest
        n = noise / std
        return (n + ((n @ P) * (ratio - 1)) @ P.T) * std

    @staticmethod
    def state_after(out: dict, t: int) -> dict[str, torch.Tensor]:
        """The state after step t of ``observe``'s output (what its "state" is after the last step)."""
        inp, post = out["inputs"], out["post"]
        return {"h": post["h"][:, t], "z": post["z"][:, t], "y1": inp["y"][:, t], "y2": inp["y1"][:, t],
                "a1": inp["a"][:, t], "a2": inp["a1"][:, t]}

    @torch.no_grad()
    def imagine(self, start: dict[str, torch.Tensor], action: torch.Tensor, samples: int = 1,
                mode: bool = False) -> dict:
        """Roll forward from ``start`` (observe's "state") under actions (B, H, A) physical, the first the action
        held after the last observed step, K = samples times: z from the prior, the forecast fed back.

        Returns {"h" (K, B, H, D), "z" (K, B, H, Z), "obs" (K, B, H, O) the forecasts, physical units}."""
        B, Hn = action.shape[:2]
        st = {k: v.repeat(samples, *([1] * (v.dim() - 1))) for k, v in start.items()}
        a = self.norm_action(action).repeat(samples, 1, 1)
        h, z, y1, y2, a1, a2 = st["h"], st["z"], st["y1"], st["y2"], st["a1"], st["a2"]
        cell = self.cell()
        hs, zs, ys = [], [], []
        for t in range(Hn):
            a2, a1 = (a2 if t == 0 else a1), a[:, t]
            lin = self.linear(y1, y2, a1, a2)
            h = cell(self.core_input(z, a1, y1), h)
            y_hat = self.forecast(h, a1, lin, y1)
            z = self.sample(self.prior(h), mode)
            fed = y_hat if self.cfg.anchor_feedback == "forecast" else y_hat + self.innovation(h, z, a1)
            y2, y1 = y1, fed
            hs.append(h)
            zs.append(z)
            ys.append(y_hat)
        traj = {"h": torch.stack(hs, 1), "z": torch.stack(zs, 1), "obs": self.physical(torch.stack(ys, 1))}
        return {k: v.unflatten(0, (samples, B)) for k, v in traj.items()}

    @torch.no_grad()
    def prior_predictive(self, h: torch.Tensor, a_prev: torch.Tensor, z: torch.Tensor,
                         forecast: torch.Tensor | None = None, rows=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance (..., O), normalised units, of o_t before it was seen: the forecast y^_t (``forecast``,
        physical (..., O), from ``observe`` or ``imagine``) and the spread of the innovations of K prior samples
        z (K, ..., Z) of z_t at h_t (..., D), a_{t-1} (..., A) normalised. rows: unused (the dreamer design's)."""
        K = z.shape[0]
        y_hat = self.coords(forecast)
        y = y_hat + self.innovation(h.expand(K, *h.shape), z, a_prev.expand(K, *a_prev.shape))
        return self.norm_obs(forecast), self.norm_obs(self.physical(y)).var(0, unbiased=False)
