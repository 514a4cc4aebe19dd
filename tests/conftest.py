import os

# Tests never touch the network.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_NO_ADVISORY_WARNINGS", "1")

import torch  # noqa: E402

# Tiny test models run fastest single-threaded, and a second intra-op thread only spins against
# whatever else shares the 2 cores.
torch.set_num_threads(1)

# `fake_hub` fixture: a fake Hugging Face Hub on 127.0.0.1 (see tests/fake_hub.py).
from fake_hub import fake_hub  # noqa: E402,F401

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _seeded_global_generators():
    """Each test starts from the same global random state, whatever ran before it: code that draws
    from the global generators (PEFT's LoRA initialisation, dropout, sampling) then gives a test the
    same numbers alone, in its file, or in the whole suite."""
    import random

    random.seed(0)
    torch.manual_seed(0)
