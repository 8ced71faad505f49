"""The evaluation's own error (the CLI reports it with the KITTI, odometry and metrics errors)."""

class EvalError(Exception):
    """An evaluation input is missing or inconsistent."""
