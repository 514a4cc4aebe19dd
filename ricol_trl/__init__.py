"""ricol-trl: Retrospective In-Context Online Learning for LLM agents, on Hugging Face TRL."""

__version__ = "0.1.0"
