"""Training on recordings.

- ``data``: recordings -> split, normalisation, batches
- ``trainer``: the training loop
- ``checkpoint``: checkpoints, resume
- ``allocator``: glibc malloc tuning for training loops
- ``bench``: the timed standard work
"""
