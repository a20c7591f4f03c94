"""Training on recordings.

- ``trainer``: the training loop (validation by :mod:`worldmodel.evaluation.openloop`)
- ``allocator``: glibc malloc tuning for training loops
- ``bench``: the timed standard work
- ``tensorboard``: the training curves, for TensorBoard
"""
