"""3DGS training (trainer.py, torch). The error below is importable without torch, so front ends
can name it before a scan loads anything heavy."""


class TrainingDiverged(RuntimeError):
    """NaN/inf kept coming back after several recoveries."""
