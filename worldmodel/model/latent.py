"""The stochastic state z and its distribution (DreamerV3), one of ``STOCHASTIC_KINDS`` (worldmodel/config.py).

categorical  S = stoch variables of K = classes each; z is S one-hots, flattened to Z = S K.
             probabilities  p = (1 - unimix) softmax(logits) + unimix / K   (unimix: every class stays possible)
             sample         one uniform u per variable, inverse CDF; z = one_hot + p - sg(p) (straight-through:
                            z's gradient goes to p)
             KL             KL(q || p) = sum q log(q / p) over classes and variables
gaussian     parameters [mean, raw] (..., 2Z), std = softplus(raw) + 0.1; z = mean + std eps; KL in closed form
none         z = tanh(parameters); the "KL" is 0.5 ||z_q - z_p||^2, the squared error of a deterministic latent

q is the posterior, p the prior. The loss balances the KL (``kl_terms``): kl_dyn = KL(sg(q) || p) trains the prior,
kl_rep = KL(q || sg(p)) the posterior. The fused loops (fused.py) call the same functions with output buffers.

Shapes: ... any leading dims, S stoch, K classes, Z = z size, P = ``param_size`` (Z, or 2Z for gaussian).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from worldmodel.config import ModelConfig

aten = torch.ops.aten


def sg(x: torch.Tensor) -> torch.Tensor:
    """Stop-gradient."""
    return x.detach()


def param_size(cfg: ModelConfig) -> int:
    """P: the size of z's distribution parameters (logits Z, or mean and raw scale 2Z for gaussian)."""
    return 2 * cfg.z_size if cfg.stochastic == "gaussian" else cfg.z_size


# --- categorical: one-hots and their rows -------------------------------------------------------------------
def class_offsets(stoch: int, classes: int, device) -> torch.Tensor:
    """(S,) the first row of every variable in a (S K, n) table: 0, K, 2K, ... (class index + offset = row)."""
    return torch.arange(0, stoch * classes, classes, device=device)


def one_hot_index(z: torch.Tensor, stoch: int, classes: int) -> torch.Tensor:
    """Row indices (..., S) into a (S K, n) table of the hot class of every variable of a one-hot z (..., Z)."""
    return z.unflatten(-1, (stoch, classes)).argmax(-1) + class_offsets(stoch, classes, z.device)


def one_hot(rows: torch.Tensor, size: int, like: torch.Tensor) -> torch.Tensor:
    """The one-hot z (..., Z = size) with ones at ``rows`` (..., S) (``one_hot_index``'s inverse), like's dtype."""
    return like.new_zeros(*rows.shape[:-1], size).scatter_(-1, rows, 1.0)


def bag(rows: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Sum of the rows ``rows`` (N, S) of ``table`` (S K, n) -> (N, n): a one-hot z (N, Z) times the table."""
    return F.embedding_bag(rows, table, mode="sum")


# --- categorical: probabilities and samples -----------------------------------------------------------------
def with_unimix(softmax: torch.Tensor, unimix: float, out: torch.Tensor | None = None) -> torch.Tensor:
    """(1 - unimix) softmax + unimix / K (..., S, K), computed as lerp(softmax, 1 / K, unimix)."""
    return torch.lerp(softmax, softmax.new_full((), 1.0 / softmax.shape[-1]), unimix, out=out)


def categorical_probs(logits: torch.Tensor, stoch: int, classes: int, unimix: float,
                      softmax_out: torch.Tensor | None = None, out: torch.Tensor | None = None):
    """(softmax, probabilities with unimix), both (..., S, K), of logits (..., Z); written into ``softmax_out``
    and ``out`` where given."""
    logits = logits.unflatten(-1, (stoch, classes))
    if softmax_out is None:
        softmax = torch.softmax(logits, -1)
    else:
        softmax = torch._softmax(logits, -1, False, out=softmax_out)
    return softmax, with_unimix(softmax, unimix, out=out)


def uniforms(shape: tuple[int, ...], like: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """The uniforms (*shape, 1) of ``sample_index`` for variables of shape (..., S), like's dtype and device, from
    ``generator`` (None: torch's default one); on the CPU one draw of (T, ..., S, 1) gives the numbers that T draws
    of (..., S, 1) would."""
    return torch.rand(*shape, 1, generator=generator, dtype=like.dtype, device=like.device)


def sample_index(probs: torch.Tensor, uniform: torch.Tensor | None, cdf: torch.Tensor | None = None,
                 out: torch.Tensor | None = None) -> torch.Tensor:
    """Class indices (..., S) of categorical probabilities (..., S, K): argmax (uniform None) or inverse-CDF
    sampling with one uniform (..., S, 1) per variable (``uniforms``); cdf (..., S, K - 1) and out (..., S, 1)
    long: buffers to write into.

    The index is the number of CDF values below u, clipped to K - 1: ``searchsorted`` over the first K - 1 CDF
    values counts exactly that (and the last one never needs counting)."""
    if uniform is None:
        return probs.argmax(-1)
    return torch.searchsorted(torch.cumsum(probs[..., :-1], -1, out=cdf), uniform, out=out).squeeze(-1)


def straight_through(z: torch.Tensor, probs: torch.Tensor) -> torch.Tensor:
    """The one-hot z (..., Z) with the gradient of probs (..., Z): z + probs - sg(probs)."""
    return z + probs - sg(probs)


class _StraightThrough(torch.autograd.Function):
    """A categorical one-hot sample z (..., Z) of logits (..., Z) as one autograd node: the value of ``sample``
    (the exact one-hot), its straight-through gradient (z's gradient to the probabilities, through the unimix
    mixture and the softmax: (1 - unimix) softmax_backward) computed by hand instead of recorded op by op."""

    @staticmethod
    def forward(ctx, logits, stoch, classes, unimix, uniform):
        softmax, probs = categorical_probs(logits, stoch, classes, unimix)
        rows = sample_index(probs, uniform) + class_offsets(stoch, classes, logits.device)
        ctx.save_for_backward(softmax)
        ctx.unimix = unimix
        return one_hot(rows, logits.shape[-1], logits)

    @staticmethod
    @once_differentiable
    def backward(ctx, dz):
        (softmax,) = ctx.saved_tensors
        d = aten._softmax_backward_data(dz.unflatten(-1, softmax.shape[-2:]) * (1.0 - ctx.unimix), softmax, -1,
                                        softmax.dtype)
        return d.flatten(-2), None, None, None, None


def sample_straight_through(logits: torch.Tensor, cfg: ModelConfig, mode: bool = False) -> torch.Tensor:
    """``sample`` for categorical z in one autograd node (``_StraightThrough``): the same draws from torch's
    generator, the same value (exactly one-hot) and gradient, fewer recorded ops."""
    u = None if mode else uniforms(logits.shape[:-1] + (cfg.stoch,), logits)
    return _StraightThrough.apply(logits, cfg.stoch, cfg.classes, cfg.unimix, u)


def gaussian(params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, std) (..., Z) of parameters (..., 2Z): std = softplus(raw) + 0.1."""
    mean, raw = params.chunk(2, -1)
    return mean, F.softplus(raw) + 0.1


def sample(params: torch.Tensor, cfg: ModelConfig, mode: bool = False) -> torch.Tensor:
    """z (..., Z) from distribution parameters (..., P); mode: the most likely z (argmax one-hots, the mean).
    Categorical samples are straight-through one-hots, one uniform per variable from torch's generator."""
    if cfg.stochastic == "categorical":
        probs = categorical_probs(params, cfg.stoch, cfg.classes, cfg.unimix)[1]
        u = None if mode else uniforms(probs.shape[:-1], probs)
        rows = sample_index(probs, u) + class_offsets(cfg.stoch, cfg.classes, probs.device)
        probs = probs.flatten(-2)
        return straight_through(one_hot(rows, cfg.z_size, probs), probs)
    if cfg.stochastic == "gaussian":
        mean, std = gaussian(params)
        return mean if mode else mean + std * torch.randn_like(std)
    return torch.tanh(params)


# --- KL -----------------------------------------------------------------------------------------------------
def _categorical_log_ratio(post, prior, stoch, classes, unimix, sq=None, q=None):
    """(softmax of q, q, softmax of p, q / p, log(q / p)), all (..., S, K), of the posterior's and the prior's
    logits (..., Z); sq, q: the posterior's where the caller has them already."""
    if sq is None:
        sq, q = categorical_probs(post, stoch, classes, unimix)
    sp, p = categorical_probs(prior, stoch, classes, unimix)
    ratio = q / p
    return sq, q, sp, ratio, torch.log(ratio)


class _CategoricalKL(torch.autograd.Function):
    """KL(q || p) (...,) of the categoricals with logits post, prior (..., Z), twice: the first output sends its
    gradient only to the prior's logits (kl_dyn), the second only to the posterior's (kl_rep).

    With d = log(q / p) and s_q, s_p the softmaxes: dKL/dpost = (1 - m) softmax_backward(d, s_q) (the + 1 of
    dKL/dq falls out of the softmax backward) and dKL/dprior = (1 - m) softmax_backward(-q / p, s_p), m = unimix.
    """

    @staticmethod
    def forward(ctx, post, prior, stoch, classes, unimix, sq=None, q=None):
        ctx.set_materialize_grads(False)
        sq, q, sp, ratio, d = _categorical_log_ratio(post, prior, stoch, classes, unimix, sq, q)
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


def kl_per_variable(post: torch.Tensor, prior: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """KL(q || p) per latent variable (..., S) (categorical) or per dimension (..., Z), from distribution parameters
    (..., P); sums to ``kl`` (to rounding, for categorical)."""
    if cfg.stochastic == "categorical":
        _, q, _, _, d = _categorical_log_ratio(post, prior, cfg.stoch, cfg.classes, cfg.unimix)
        return torch.linalg.vecdot(q, d)
    if cfg.stochastic == "gaussian":
        (mq, sq), (mp, sp) = gaussian(post), gaussian(prior)
        return torch.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5
    return 0.5 * (torch.tanh(post) - torch.tanh(prior)) ** 2


def kl_terms(post: torch.Tensor, prior: torch.Tensor, cfg: ModelConfig, post_probs=None):
    """(kl_dyn, kl_rep) = (KL(sg(q) || p), KL(q || sg(p))) (...,), summed over the latent variables, of parameters
    (..., P): the KL balancing terms. Categorical: from one pass over both distributions (``_CategoricalKL``);
    post_probs: the posterior's (softmax, probabilities) (..., S, K) where the filtering loop has them already."""
    if cfg.stochastic == "categorical":
        sq, q = (None, None) if post_probs is None else post_probs
        return _CategoricalKL.apply(post, prior, cfg.stoch, cfg.classes, cfg.unimix, sq, q)
    return kl(sg(post), prior, cfg), kl(post, sg(prior), cfg)


def kl_of_terms(kl_dyn: torch.Tensor, kl_rep: torch.Tensor) -> torch.Tensor:
    """KL(q || p) from its balancing terms: the value once, the gradient to both sides."""
    return kl_dyn + (kl_rep - sg(kl_rep))


def kl(post: torch.Tensor, prior: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """KL(q || p) (...,) summed over the latent variables, for parameters (..., P), the gradient to both."""
    if cfg.stochastic == "categorical":
        return kl_of_terms(*kl_terms(post, prior, cfg))
    return kl_per_variable(post, prior, cfg).sum(-1)


class Latent:
    """The distribution as methods of a dynamics model with a ``cfg`` (RSSM, TransformerDynamics)."""

    cfg: ModelConfig

    def sample(self, params: torch.Tensor, mode: bool = False) -> torch.Tensor:
        """``sample`` with the model's config."""
        return sample(params, self.cfg, mode)

    def kl(self, post: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        """``kl`` with the model's config."""
        return kl(post, prior, self.cfg)
