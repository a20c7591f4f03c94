"""Which class is which design (``ModelConfig.design``): 'anchored' is :class:`.anchored.AnchoredWorldModel`,
'dreamer' :class:`.world_model.WorldModel`. Both offer observe, imagine, norm_obs, set_normalisation and
set_precision; their losses are :func:`.loss.world_model_loss`."""

from __future__ import annotations

from worldmodel.config import ModelConfig
from .anchored import AnchoredWorldModel
from .world_model import DataSpec, WorldModel


def make_model(cfg: ModelConfig, spec: DataSpec):
    """An untrained model of ``cfg.design`` for data of ``spec``."""
    return AnchoredWorldModel(cfg, spec) if cfg.design == "anchored" else WorldModel(cfg, spec)


def prepare(model, train) -> None:
    """Fit what the design takes from the training split ([(obs (T, O), action (T, A))] physical), after
    ``set_normalisation``: the anchored design's bases and linear skip, the dreamer design's decoder bases."""
    if model.design == "anchored":
        model.prepare(train)
    elif model.bases:
        model.fit_bases([obs for obs, _ in train])
