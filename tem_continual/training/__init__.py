"""Training: one loop (``loop.py``), TEM's two phases, the Oh baseline's curriculum."""

from tem_continual.training.baseline import finetune, train_oh
from tem_continual.training.loop import History, train
from tem_continual.training.phases import train_phase1, train_phase2
from tem_continual.training.windows import (
    Windows,
    windows_from_trajectories,
    windows_from_transitions,
)

__all__ = [
    "History",
    "Windows",
    "finetune",
    "train",
    "train_oh",
    "train_phase1",
    "train_phase2",
    "windows_from_trajectories",
    "windows_from_transitions",
]
