"""Recordings as a model sees them: the runs, their split and normalisation, and the readings scored on them.

- ``loader``: recordings -> split, normalisation, batches (``load``, ``Dataset``, ``Episode``)
- ``readings``: the physical readings (a temperature, one spectrum), their coordinates and per-reading errors
"""
