"""World models trained on MCAP recordings of plants (see README.md)."""

__version__ = "0.1.0"
