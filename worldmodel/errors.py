"""The world model's user-facing errors; each message is one line. Kept free of torch so the CLI starts fast."""


class DataError(Exception):
    """The data cannot be used as asked."""


class TrainError(Exception):
    """Training cannot start or go on as asked."""


class CheckpointError(Exception):
    """A checkpoint cannot be used (missing, corrupt, foreign, or for other data)."""
