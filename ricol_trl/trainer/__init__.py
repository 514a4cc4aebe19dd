"""The RICOL trainer, in TRL's shape: one config dataclass, one ``transformers.Trainer``."""

from .ricol_config import ADVANTAGE_ESTIMATORS, RICOLConfig
from .ricol_trainer import RICOLTrainer
from .storage import last_complete_checkpoint

__all__ = ["RICOLConfig", "RICOLTrainer", "ADVANTAGE_ESTIMATORS", "last_complete_checkpoint"]
