"""The training application: MAAC's trainer, its schedule, checkpoints, logging and configs.

A TorchRL pipeline composes the library (critic, actor, loss, updater, replay transform) without
this package; ``train.py`` and the benchmarks use it to run MAAC's schedule end to end.
"""

from .schedule import MAACSchedule
from .trainer import MAACTrainer

__all__ = ["MAACSchedule", "MAACTrainer"]
