"""Typed configuration of the world model, its data and its training; saved whole into every checkpoint.

Every field is checked when a config is made (here, in one place, for the command line and the library alike):
a choice outside its list, a count below its least value, a number outside its range, NaN or an infinity is a
ValueError that names the field.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field

DESIGNS = ("anchored", "dreamer")
ANCHOR_FEEDBACK = ("forecast", "sample")
ANCHOR_SKIP_FITS = ("least_squares", "huber")
ANCHOR_SCALES = ("std", "mad")
ANCHOR_CORRECTIONS = ("linear", "symexp")
STOCHASTIC_KINDS = ("categorical", "gaussian", "none")
MODEL_KINDS = ("rssm", "transformer")
PRECISIONS = ("auto", "float32", "bfloat16")
RECON_WEIGHTINGS = ("dims", "groups")
OBS_LOSSES = ("symlog_mse", "gaussian_nll")
LR_SCHEDULES = ("constant", "cosine")


def _count(obj, least: int, *names: str) -> None:
    """Each field ``names`` of ``obj`` is an integer >= ``least``."""
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {v!r}")


def _number(obj, name: str, low: float = 0.0, high: float = math.inf, *, low_open: bool = False,
            high_open: bool = False) -> None:
    """The field ``name`` of ``obj`` is a finite number within low..high (the ends open or closed)."""
    v = getattr(obj, name)
    ok = isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) and \
        (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not ok:
        span = (f"> {low:g}" if low_open else f">= {low:g}") if high == math.inf else \
            f"within {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise ValueError(f"{name} must be a finite number {span}, got {v!r}")


def _choice(obj, name: str, choices: tuple[str, ...]) -> None:
    if getattr(obj, name) not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {getattr(obj, name)!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and loss weights. Defaults follow DreamerV3 scaled to small vector observations."""

    design: str | None = None
    """'anchored' (``model/anchored.py``): the RSSM whose forecast starts from what was measured (the last
    observation enters the recurrence, a linear skip fitted by least squares, the forecast decoded as its
    correction, trained on its own open-loop rollouts); 'dreamer' (``model/world_model.py``): DreamerV3's world
    model, decoders of (h, z), with the departures the fields below name. None: 'anchored' for the RSSM with
    categorical latents (the default), 'dreamer' for the transformer and other latents, which only it has.
    Checkpoints made before this field existed are 'dreamer'."""
    kind: str = "rssm"
    """'rssm' (recurrent state-space model) or 'transformer' (causal transformer over the same latents)."""
    stochastic: str = "categorical"
    """Stochastic state z: 'categorical' (stoch x classes one-hots), 'gaussian' (stoch dims), 'none' (deterministic)."""
    deter: int = 256
    """Size of the deterministic state h (GRU), or the transformer's model width."""
    hidden: int = 256
    """Hidden units of the input layer and of the prior / posterior heads."""
    stoch: int = 32
    """Number of categorical variables (or Gaussian dimensions) in z."""
    classes: int = 32
    """Classes per categorical variable."""
    unimix: float = 0.01
    """Share of the uniform distribution mixed into every categorical (DreamerV3: 1 %)."""
    embed: int = 256
    """Size of the encoder output e_t."""
    encoder_layers: int = 2
    encoder_units: int = 256
    decoder_layers: int = 2
    decoder_units: int = 256
    obs_loss: str = "symlog_mse"
    """Reconstruction loss: 'symlog_mse' or 'gaussian_nll' (learned per-dimension scale)."""
    recon_weighting: str = "groups"
    """How the observation groups (channels) share the reconstruction loss: 'groups' (every group alike in total:
    a group's sum over its dimensions times O / (G size), O dimensions in G groups; a departure from DreamerV3) or
    'dims' (DreamerV3: every dimension alike, so a 128-wavelength spectrum outweighs 5 scalar readings 25 to 1,
    and the jacket temperature and coolant inlet are barely learned: benchmarks/bench_accuracy.py,
    docs/results.md)."""
    decoder_action: bool = True
    """Decoders (and the reward and continue heads) also see the previous action a_{t-1}, the one h_t was formed
    from (a departure from DreamerV3, whose heads see (h, z) only): a reading that shows the applied input, such
    as a coolant inlet temperature, is then decoded from the input itself instead of from what the latent kept."""
    decoder_symlog: bool = True
    """Decoders predict symlog of the normalised observation (DreamerV3). False: the normalised observation
    itself, so that an excursion far from the training mean (a runaway at 7 standard deviations) is weighed at its
    size rather than compressed by the logarithm (with normalised inputs, symlog's robustness to unknown scales is
    not needed)."""
    decoder_basis: int = 0
    """0: every observation group is decoded column by column (DreamerV3). k > 0: a group of at least 32 columns
    (and more than k; ``world_model.BASIS_MIN_COLUMNS``) is decoded as k coefficients on the leading principal
    components of its normalised columns on the training split (``WorldModel.fit_bases``), and its loss is
    measured in that subspace: a spectrum's per-wavelength white noise, which no latent can predict, is then not
    a target the posterior is pushed to encode."""
    prior_recon: float = 3.0
    """Weight of a second reconstruction term: o_t decoded from a prior sample z_t ~ p(z_t | h_t) instead of the
    posterior's (PlaNet's overshooting at distance 1; 0: DreamerV3, whose decoders only ever see posterior
    samples). It trains the prior and the decoders so that what imagination decodes is the observation, not the
    part of it no prior can foresee that a posterior sample carries (the readings' noise). On the reactor (3
    seeds, docs/results.md) weight 1 made the 5 to 50-step forecasts vary less across seeds and stopped the
    coolant flow's noise being encoded; weight 3, against 1, lowered the error of every reading at horizons 1, 5,
    20 and 50 but the coolant flow's at 50 (0.770 against 0.768: that reading is noise)."""
    kl_dyn: float = 0.5
    """Weight of the dynamics term KL(sg(posterior) || prior), which trains the prior."""
    kl_rep: float = 0.1
    """Weight of the representation term KL(posterior || sg(prior)), which regularises the posterior."""
    free_nats: float = 1.0
    """Free bits: each KL term, summed over the latent variables, is clipped from below at this many nats."""
    anchor_basis: int = 8
    """anchored: a group of at least 32 columns (a spectrum) is represented by this many principal components of
    its normalised columns on the training split (0: column by column)."""
    anchor_ridge: float = 1e-4
    """anchored: ridge penalty of the linear skip's least squares, per training row (standardised regressors)."""
    anchor_skip_fit: str = "huber"
    """anchored: how the linear skip is fitted: "huber" (ridge with Huber weights by iteratively reweighted least
    squares, each reading's residuals scaled by their MAD, c = 1.345: the runaway and fault steps that dominate
    the squared error weigh less, so the skip fits normal operation), or "least_squares" (ridge; the default
    before 2026-12-24: on the reactor its pressure row followed the runaways, P_t from the temperatures' lags
    with P_{t-1} at -0.03, and put the temperature sensor's noise into every pressure forecast, 34 times
    persistence's error one step ahead in normal operation, docs/results.md)."""
    anchor_scale: str = "std"
    """anchored: how s, the scale of the linear skip's one-step residuals on the training split, is measured:
    "std" (their standard deviation) or "mad" (1.4826 times their median absolute deviation: the residuals of
    normal operation, which a runaway's hundredfold residuals do not inflate). s is the unit of the forecast's
    correction and of the innovation the encoder reads."""
    anchor_correction: str = "linear"
    """anchored: the forecast's correction of the skip, s * g(h, a) ("linear") or s * symexp(g(h, a))
    ("symexp": fine near zero, where normal operation is, and still reaching the hundredfold corrections of a
    runaway; for s from the MAD, ``anchor_scale`` 'mad')."""
    anchor_forecast_obs: bool = False
    """anchored: the forecast head also reads the last coordinates y~_{t-1} at full precision, g(h_t, a_{t-1},
    y~_{t-1}) (a NARX correction of the skip; its branch runs the step-by-step loop, not fused_branch.py)."""
    anchor_skip_trainable: bool = False
    """anchored: the linear skip stays as fitted at set-up (True: trained with the rest after it; on the reactor
    that made the coupled jacket and coolant-inlet readings drift 50 steps out: 0.07 and 0.09 against 0.03 and
    0.05 fixed, the mean of 3 and 2 seeds, docs/results.md)."""
    anchor_huber: float = 3.0
    """anchored: errors beyond this many typical errors of their reading and horizon weigh linearly, not
    quadratically (``model/anchored_loss.py``)."""
    anchor_start: tuple[int, int] = (8, 14)
    """anchored: the open-loop branch starts after this many filtered steps (uniform between the two, per batch),
    and imagines to the end of the sequence: a 64-step sequence trains horizons up to 50-56."""
    anchor_feedback: str = "forecast"
    """anchored: what imagination feeds back as the next step's last observation: 'forecast' (the forecast y^)
    or 'sample' (the forecast plus the innovation of a prior sample)."""
    open_loop: float = 1.0
    """anchored: weight of the open-loop term (0: filter terms only, no imagination in training)."""
    anchor_branch_z_grad: bool = False
    """anchored: the open-loop branch's latent samples (the filtered z it starts from, the prior's samples) carry
    no gradient, so the prior is fitted by the KL alone and the open-loop term cannot shape it to serve the
    forecast (the KL surprise the monitor reads stays a fit of the posterior); True: straight-through gradients
    through them, as the posterior's samples have."""
    transformer_layers: int = 2
    transformer_heads: int = 4
    transformer_context: int = 64
    """Longest history the transformer attends to, steps."""

    def __post_init__(self) -> None:
        if self.design is None:
            anchored = self.kind == "rssm" and self.stochastic == "categorical"
            object.__setattr__(self, "design", "anchored" if anchored else "dreamer")
        for name, choices in (("design", DESIGNS), ("kind", MODEL_KINDS), ("stochastic", STOCHASTIC_KINDS),
                              ("obs_loss", OBS_LOSSES), ("recon_weighting", RECON_WEIGHTINGS),
                              ("anchor_feedback", ANCHOR_FEEDBACK), ("anchor_skip_fit", ANCHOR_SKIP_FITS),
                              ("anchor_scale", ANCHOR_SCALES), ("anchor_correction", ANCHOR_CORRECTIONS)):
            _choice(self, name, choices)
        _count(self, 1, "deter", "hidden", "stoch", "classes", "embed", "encoder_units", "decoder_units",
               "transformer_layers", "transformer_heads", "transformer_context")
        _count(self, 0, "encoder_layers", "decoder_layers", "decoder_basis", "anchor_basis")
        for name in ("prior_recon", "kl_dyn", "kl_rep", "free_nats", "anchor_ridge", "open_loop"):
            _number(self, name)
        _number(self, "anchor_huber", low_open=True)
        start = self.anchor_start
        if isinstance(start, str) or len(start) != 2 or not all(isinstance(v, numbers.Integral) and
                                                                not isinstance(v, bool) for v in start) \
                or not 2 <= start[0] <= start[1]:
            raise ValueError(f"anchor_start must be two integers 2 <= first <= second, got {start!r}")
        if self.design == "anchored" and (self.kind != "rssm" or self.stochastic != "categorical"):
            raise ValueError("the anchored design is an RSSM with a categorical stochastic state: use --design "
                             "dreamer for the transformer or other latents")
        _number(self, "unimix", 0, 1, high_open=True)
        if self.kind == "transformer" and self.deter % self.transformer_heads:
            raise ValueError("the transformer's width (deter) must be divisible by transformer_heads")

    @property
    def z_size(self) -> int:
        """Flattened size of z."""
        if self.stochastic == "categorical":
            return self.stoch * self.classes
        return self.stoch


@dataclass(frozen=True)
class DataConfig:
    """Which channels are observations and actions, the sample clock of foreign files, and how the runs are split."""

    obs: tuple[str, ...] = ()
    """Observation channels (topics) or field paths (``/joint_states.position``: a topic, a dot, the field below
    the message root); empty: the recordings' observation_channels metadata."""
    action: tuple[str, ...] = ()
    """Action channels or field paths; empty: the recordings' action_channels metadata."""
    rate_hz: float | None = None
    """The sample clock (Hz) that foreign files' topics (``plants.recording.foreign.resample``) are aligned to;
    None: the slowest observation topic's median rate. A checkpoint stores the rate its training used. Set, or with
    field paths, or for files without this project's metadata record, the files are read by field path."""
    gap_periods: float = 3.0
    """Foreign files: a topic silent for longer than this many periods (of the clock, or its own where longer)
    splits the run into segments."""
    validation_fraction: float = 0.1
    """Share of runs held out for validation, within (0, 1) (rounded; at least one run). Split by run, never by
    time."""
    split_seed: int = 0
    """Seed of the run permutation that decides the split."""

    def __post_init__(self) -> None:
        for name in ("obs", "action"):
            if not all(isinstance(t, str) for t in getattr(self, name)):
                raise ValueError(f"{name} must be channel names (topics) or field paths, got {getattr(self, name)!r}")
        if self.rate_hz is not None:
            _number(self, "rate_hz", low_open=True)
        _number(self, "gap_periods", low_open=True)
        _number(self, "validation_fraction", 0, 1, low_open=True, high_open=True)
        _count(self, 0, "split_seed")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000
    batch: int = 16
    seq: int = 64
    lr: float = 3e-4
    """Peak learning rate of AdamW."""
    warmup: int = 200
    """Linear learning-rate warm-up, optimiser steps."""
    lr_schedule: str = "constant"
    """After the warm-up: 'constant' (DreamerV3) or 'cosine' (half a cosine from lr down to lr_final_fraction * lr
    at the last step; the model's finer detail, such as a temperature to a few tenths of a kelvin, needs the
    smaller steps)."""
    lr_final_fraction: float = 0.05
    """Learning rate at the last step of the 'cosine' schedule, as a fraction of lr."""
    weight_decay: float = 0.0
    grad_clip: float = 100.0
    """Global gradient-norm clip."""
    seed: int = 0
    validate_every: int = 250
    """Optimiser steps between validations (and the last step)."""
    horizons: tuple[int, ...] = (1, 5, 10, 20)
    """Open-loop horizons (steps after the context) at which validation reports normalised MSE."""
    context: int = 16
    """Observed steps before open-loop prediction in validation."""
    validation_samples: int = 8
    """Samples whose mean is validation's open-loop prediction (1: the mode rollout)."""
    checkpoint_every: int = 500
    """Optimiser steps between checkpoints (one is also written at the end and on Ctrl-C)."""
    checkpoint_minutes: float = 10.0
    """Also checkpoint when this much wall time passed since the last one."""
    device: str = "cpu"
    precision: str = "auto"
    """Operand type of the batched matmuls: 'float32', 'bfloat16' (mixed precision; see
    ``WorldModel.set_precision``) or 'auto' (bfloat16 for models 256 wide or more on CPUs with AMX, else float32:
    ``model.resolve_precision``)."""

    def __post_init__(self) -> None:
        _choice(self, "precision", PRECISIONS)
        _choice(self, "lr_schedule", LR_SCHEDULES)
        _count(self, 1, "steps", "batch", "seq", "validate_every", "context", "validation_samples",
               "checkpoint_every")
        _count(self, 0, "warmup", "seed")
        _number(self, "lr", low_open=True)
        _number(self, "grad_clip", low_open=True)
        _number(self, "checkpoint_minutes", low_open=True)
        _number(self, "weight_decay")
        _number(self, "lr_final_fraction", 0, 1)
        if not self.horizons or isinstance(self.horizons, str) or \
                not all(isinstance(h, numbers.Integral) and not isinstance(h, bool) and h >= 1 for h in self.horizons):
            raise ValueError(f"horizons must be integers >= 1, at least one, got {self.horizons!r}")
        if not isinstance(self.device, str):
            raise ValueError(f"device must be a name such as 'cpu' or 'cuda', got {self.device!r}")


@dataclass(frozen=True)
class RunConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        if self.model.design == "anchored" and self.train.precision == "bfloat16":
            raise ValueError("precision bfloat16 is implemented for the dreamer design only; the anchored design "
                             "computes in float32 (use --precision auto or float32, or --design dreamer)")


def demo_config(train_steps: int, seed: int, design: str = "anchored") -> RunConfig:
    """The demo's recipe (``worldmodel demo``, ``benchmarks/bench_accuracy.py``): a small model that learns the reactor
    in minutes on a laptop CPU, the anchored design (its learning rate 3e-4) or the dreamer design with the recipe it
    had before (5e-4)."""
    model = ModelConfig(design=design, deter=128, hidden=128, embed=128, stoch=16, classes=16, encoder_units=128,
                        decoder_units=128)
    lr = 3e-4 if design == "anchored" else 5e-4
    train = TrainConfig(steps=train_steps, batch=16, seq=64, lr=lr, warmup=100, seed=seed,
                        validate_every=max(1, train_steps // 3), checkpoint_every=train_steps, context=16,
                        horizons=(1, 5, 10, 20))
    return RunConfig(model, DataConfig(validation_fraction=0.15), train)


def to_dict(cfg) -> dict:
    return asdict(cfg)


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def run_config_from_dict(d: dict) -> RunConfig:
    """Inverse of ``to_dict(RunConfig)``; raises TypeError / ValueError on unknown or invalid fields. A model
    section without ``design`` comes from before the anchored design existed: it is 'dreamer'; one without
    ``anchor_branch_z_grad`` from before that option: its branch had the latent gradients (True); one without
    ``anchor_skip_fit`` or ``anchor_scale``: its skip was least squares and s their standard deviation."""
    model = _tuples(d["model"])
    model.setdefault("design", "dreamer")
    model.setdefault("anchor_branch_z_grad", True)
    model.setdefault("anchor_skip_fit", "least_squares")
    model.setdefault("anchor_scale", "std")
    return RunConfig(model=ModelConfig(**model), data=DataConfig(**_tuples(d["data"])),
                     train=TrainConfig(**_tuples(d["train"])))
