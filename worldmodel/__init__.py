"""World models trained on MCAP recordings of plants (see README.md).

- ``config``: the typed configurations (dataclasses)
- ``errors``: the errors reported in one line
- ``device``: the --device check (is CUDA there)
- ``progress``: the progress bars every command shares
- ``results``: writes measured tables into docs/results.md
- ``outputs``: writes of the files that matter (atomic, a full disk reported)
- ``checkpoint``: checkpoints, and the trained model loaded from one
- ``pca``: principal axes with deterministic signs
- ``model``: the world model
- ``data``: recordings as training and evaluation read them: runs, split, normalisation, readings
- ``training``: training on recordings
- ``evaluation``: open-loop prediction on held-out runs
- ``monitoring``: online fault monitoring
- ``rerun``: Rerun recordings (.rrd), the only code that imports rerun
- ``workbench``: the uncertainty-triggered experiment loop
- ``cli``: the ``worldmodel`` command
"""

__version__ = "0.1.0"
