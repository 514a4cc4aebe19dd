"""ricol-trl: Retrospective In-Context Online Learning for LLM agents, on Hugging Face TRL.

``from ricol_trl import RICOLConfig, RICOLTrainer`` gives the trainer (imported on first use, so
that ``import ricol_trl.envs`` stays light).
"""

__version__ = "0.1.0"

__all__ = ["RICOLConfig", "RICOLTrainer", "__version__"]


def __getattr__(name):
    if name in ("RICOLConfig", "RICOLTrainer"):
        from . import trainer

        return getattr(trainer, name)
    raise AttributeError(f"module 'ricol_trl' has no attribute {name!r}")
