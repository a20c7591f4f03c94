"""keep_freed_memory: training steps stop page-faulting their freed blocks back in (glibc on Linux)."""

import os
import subprocess
import sys

import pytest

# Training steps of the standard work (bench.py) on one thread; the median page faults per step of the last ones
# are printed (a median, so that one step disturbed by the rest of the machine does not decide the test).
SCRIPT = """
import resource, statistics, sys, torch
from worldmodel.training.allocator import keep_freed_memory
from worldmodel.config import ModelConfig
from worldmodel.model.loss import world_model_loss
from worldmodel.model.world_model import DataSpec, WorldModel
from worldmodel.training.trainer import make_optimizer
torch.set_num_threads(1)
applied = keep_freed_memory() if sys.argv[1] == "tuned" else False
torch.manual_seed(0)
model = WorldModel(ModelConfig(), DataSpec((("obs", 8),), 2))
opt = make_optimizer(model, lr=1e-4)
B, T = 16, 50
batch = {"obs": torch.randn(B, T, 8), "action": torch.randn(B, T, 2), "is_first": torch.zeros(B, T, dtype=torch.bool)}
def step():
    loss, _ = world_model_loss(model, batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
for _ in range(10):
    step()
faults = []
for _ in range(15):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    step()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(applied, int(statistics.median(faults)))
"""


# glibc's default thresholds are dynamic, so whether untuned steps fault depends on the machine (585 pages per step
# here, 0 on a CI machine). Both runs start from thresholds that return every freed block to the kernel (glibc reads
# these variables at start-up; keep_freed_memory's mallopt overrides them), so the untuned run is a control that
# faults on any glibc.
ADVERSE_MALLOC = {"MALLOC_TRIM_THRESHOLD_": "0", "MALLOC_MMAP_THRESHOLD_": "65536"}


def _faults_per_step(mode: str) -> tuple[str, int]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MALLOC_", "GLIBC_TUNABLES", "LD_PRELOAD"))}
    out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True,
                         env={**env, **ADVERSE_MALLOC})
    applied, faults = out.stdout.split()
    return applied, int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_training_steps_reuse_freed_memory():
    applied, tuned = _faults_per_step("tuned")
    _, plain = _faults_per_step("plain")
    assert applied == "True"
    # untuned, glibc returns freed blocks to the kernel and faults them in again every step (median ~43,000 pages
    # here); tuned, the heap keeps them (median 0; a mean over ten steps reached 138 once in CI)
    assert plain >= 1000, f"the untuned control did not fault ({plain} pages per step): is this glibc?"
    assert tuned <= plain // 100, (tuned, plain)
