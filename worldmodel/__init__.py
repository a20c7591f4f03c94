"""World models trained on MCAP recordings of plants (see README.md).

- ``config``: the typed configurations (dataclasses)
- ``errors``: the errors reported in one line
- ``device``: the --device check (is CUDA there)
- ``progress``: the progress bars every command shares
- ``results``: writes measured tables into docs/results.md
- ``model``: the world model
- ``training``: training on recordings
- ``evaluation``: open-loop prediction on held-out runs
- ``monitoring``: online fault monitoring
- ``rerun``: Rerun recordings (.rrd), the only code that imports rerun
- ``workbench``: the uncertainty-triggered experiment loop
- ``cli``: the ``worldmodel`` command
"""

__version__ = "0.1.0"
