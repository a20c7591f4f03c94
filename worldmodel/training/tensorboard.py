"""TensorBoard curves of a training run: the event files DreamerV3's and dreamerv3-torch's users open first.

``train`` writes them into the run folder (or ``--logdir``); ``tensorboard --logdir RUN`` shows them. Tags:

- ``loss/``: the total and every term of the design's loss (``loss/total``, ``loss/kl_dyn``, ``loss/recon`` ...);
- ``kl/``: the KL(posterior || prior) per step (``kl/per_step``, before free bits) and the share of steps the free
  bits hold up (``kl/free_bits_share``);
- ``error/``: the anchored design's plain mean squared errors (``error/recon``, ``error/forecast``, ``error/open``);
- ``opt/``: ``opt/grad_norm`` (before clipping) and ``opt/lr``; ``speed/``: ``speed/steps_per_s`` and
  ``speed/data_wait_fraction``;
- ``val/``: the validation loss (``val/loss``, ``val/recon``, ``val/kl``), the open-loop normalised MSE per reading
  at each validation horizon (``val/T_K/h1``, ``val/absorbance/h20`` ...) and its mean over readings
  (``val/mean/h1``).

A resumed run continues the same curves: its writer starts with TensorBoard's purge marker at the checkpoint's step,
so the steps a killed run logged after its last checkpoint are dropped, as ``metrics.jsonl``'s are.
"""

from __future__ import annotations

from pathlib import Path

from worldmodel.errors import TrainError
from worldmodel.data.readings import short_name

FLUSH_S = 15
"""Seconds between flushes of the event file (curves a watcher sees lag by at most this)."""
_KEYS = {"loss": "loss/total", "kl": "kl/per_step", "kl_free_share": "kl/free_bits_share",
         "grad_norm": "opt/grad_norm", "lr": "opt/lr", "data_wait_fraction": "speed/data_wait_fraction",
         "steps_per_s": "speed/steps_per_s", "branch_start": "loss/branch_start"}


def tag(key: str) -> str:
    """The TensorBoard tag of a training metric of ``metrics.jsonl``."""
    if key in _KEYS:
        return _KEYS[key]
    if key.startswith("mse/"):
        return "error/" + key[4:]
    return "loss/" + key


class Curves:
    """The event files of one run in ``logdir`` (made if missing). ``start_step``: the step the run starts from
    (a resume's checkpoint step: curves logged after it by an earlier writer are purged). One line TrainError
    where TensorBoard is not installed."""

    def __init__(self, logdir: str | Path, start_step: int = 0):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise TrainError("TensorBoard is not installed (pip install tensorboard), or train with "
                             "--no-tensorboard") from None
        self.logdir = Path(logdir)
        self.writer = SummaryWriter(str(self.logdir), purge_step=start_step or None, flush_secs=FLUSH_S)

    def train(self, step: int, metrics: dict) -> None:
        """One logged training step: every number of ``metrics`` under its tag."""
        for key, value in metrics.items():
            if key != "step" and isinstance(value, (int, float)):
                self.writer.add_scalar(tag(key), float(value), step)

    def validation(self, result: dict) -> None:
        """One validation (the trainer's ``validate`` result)."""
        step = result["step"]
        for key, name in (("val_loss", "loss"), ("val_recon", "recon"), ("val_kl", "kl")):
            if key in result:
                self.writer.add_scalar(f"val/{name}", float(result[key]), step)
        for key, value in result.items():
            if key.startswith("nmse_h"):
                self.writer.add_scalar(f"val/mean/h{key[6:]}", float(value), step)
        names = list(result.get("readings", {}))
        for name, by_h in result.get("readings", {}).items():
            label = short_name(name, names).strip("/").replace(" ", "_")
            for h, value in by_h.items():
                self.writer.add_scalar(f"val/{label}/h{h}", float(value), step)

    def close(self) -> None:
        self.writer.close()
