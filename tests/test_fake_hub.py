"""Real push_to_hub code paths (datasets, transformers, peft) against the fake Hub on 127.0.0.1."""

from __future__ import annotations

import io
import json
import os
import socket

import pytest

from fake_hub import FakeHub, fake_hub  # noqa: F401  (fake_hub is a pytest fixture)


def _tiny_llama():
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    config = LlamaConfig(vocab_size=64, hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                         num_key_value_heads=1, intermediate_size=32)
    return LlamaForCausalLM(config).eval()


def _assert_only_fake_hub_was_used(hub: FakeHub) -> None:
    assert hub.requests, "the fake hub saw no request"
    assert not hub.unhandled, f"requests the fake hub does not implement: {hub.unhandled}"
    assert not hub.errors, hub.errors
    assert not hub.blocked_hosts


# ---------------------------------------------------------------------------------------------- datasets
def test_dataset_push_to_hub_uploads_parquet(fake_hub):
    import pyarrow.parquet as pq
    from datasets import Dataset

    data = {"prompt": ["go left", "pick up the key", "open the door"], "reward": [0.0, 0.5, 1.0],
            "steps": [[1, 2], [3], []]}
    Dataset.from_dict(data).push_to_hub("user/ds")

    files = fake_hub.files("user/ds", repo_type="dataset")
    parquet = [p for p in files if p.endswith(".parquet")]
    assert parquet == ["data/train-00000-of-00001.parquet"]
    assert pq.read_table(io.BytesIO(files[parquet[0]])).to_pydict() == data
    assert "README.md" in files  # dataset card with the features/splits metadata
    # The parquet went through the LFS protocol (batch + PUT), the card was inlined in the commit.
    assert fake_hub.lfs_paths("user/ds", repo_type="dataset") == set(parquet)
    assert ("POST", "/datasets/user/ds.git/info/lfs/objects/batch") in fake_hub.requests
    assert any(m == "PUT" and p.startswith("/_fake_lfs/") for m, p in fake_hub.requests)
    assert ("POST", "/api/datasets/user/ds/commit/main") in fake_hub.requests
    _assert_only_fake_hub_was_used(fake_hub)


def test_load_dataset_reads_back_pushed_dataset(fake_hub):
    from datasets import Dataset, load_dataset

    data = {"x": [1, 2, 3, 4], "y": ["a", "b", "c", "d"]}
    Dataset.from_dict(data).push_to_hub("user/ds2")
    loaded = load_dataset("user/ds2", split="train")
    assert loaded.to_dict() == data
    _assert_only_fake_hub_was_used(fake_hub)


# ---------------------------------------------------------------------------------------------- transformers
def test_model_push_to_hub_and_from_pretrained(fake_hub):
    import torch
    from safetensors.torch import load as load_safetensors
    from transformers import LlamaForCausalLM

    model = _tiny_llama()
    model.push_to_hub("user/m")

    files = fake_hub.files("user/m")
    assert {"config.json", "model.safetensors"} <= set(files)
    assert json.loads(files["config.json"])["hidden_size"] == 16
    assert "model.safetensors" in fake_hub.lfs_paths("user/m")
    expected = model.state_dict()
    uploaded = load_safetensors(files["model.safetensors"])
    assert set(uploaded) <= set(expected)
    for name, tensor in uploaded.items():
        torch.testing.assert_close(tensor, expected[name], rtol=0, atol=0)

    # Download path: from_pretrained against the fake hub (HEAD/GET .../resolve/...).
    reloaded = LlamaForCausalLM.from_pretrained("user/m").eval()
    for name, tensor in reloaded.state_dict().items():
        torch.testing.assert_close(tensor, expected[name], rtol=0, atol=0)
    ids = torch.tensor([[1, 2, 3]])
    with torch.no_grad():
        torch.testing.assert_close(reloaded(ids).logits, model(ids).logits)
    head = fake_hub.branches("user/m")["main"]  # transformers resolves "main" to a commit first
    assert ("GET", f"/user/m/resolve/{head}/model.safetensors") in fake_hub.requests
    _assert_only_fake_hub_was_used(fake_hub)


def test_tokenizer_push_to_hub(fake_hub):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import AutoTokenizer, PreTrainedTokenizerFast

    vocab = {"[UNK]": 0, "[PAD]": 1, "go": 2, "left": 3, "right": 4}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="[UNK]"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tok = PreTrainedTokenizerFast(tokenizer_object=backend, unk_token="[UNK]", pad_token="[PAD]")
    tok.push_to_hub("user/tok")

    files = fake_hub.files("user/tok")
    assert {"tokenizer.json", "tokenizer_config.json"} <= set(files)
    reloaded = AutoTokenizer.from_pretrained("user/tok")
    assert reloaded("go left right")["input_ids"] == tok("go left right")["input_ids"] == [2, 3, 4]
    _assert_only_fake_hub_was_used(fake_hub)


# ---------------------------------------------------------------------------------------------- peft
def test_peft_lora_adapter_push_to_hub(fake_hub):
    import torch
    from peft import LoraConfig, PeftModel, get_peft_model
    from safetensors.torch import load as load_safetensors

    model = get_peft_model(_tiny_llama(), LoraConfig(r=2, lora_alpha=4, target_modules=["q_proj", "v_proj"],
                                                     init_lora_weights=False))
    model.push_to_hub("user/lora")

    files = fake_hub.files("user/lora")
    assert {"adapter_config.json", "adapter_model.safetensors"} <= set(files)
    adapter_config = json.loads(files["adapter_config.json"])
    assert adapter_config["peft_type"] == "LORA" and adapter_config["r"] == 2
    weights = load_safetensors(files["adapter_model.safetensors"])
    assert weights and all("lora_" in k for k in weights)
    assert "model.safetensors" not in files  # only the adapter is pushed

    reloaded = PeftModel.from_pretrained(_tiny_llama(), "user/lora").eval()
    ids = torch.tensor([[4, 5, 6]])
    with torch.no_grad():
        torch.testing.assert_close(reloaded(ids).logits, model.eval()(ids).logits)
    _assert_only_fake_hub_was_used(fake_hub)


def test_trainer_push_to_hub(fake_hub, tmp_path):
    from datasets import Dataset
    from transformers import Trainer, TrainingArguments

    train = Dataset.from_dict({"input_ids": [[1, 2, 3, 4]] * 4, "labels": [[1, 2, 3, 4]] * 4})
    args = TrainingArguments(output_dir=str(tmp_path), push_to_hub=True, hub_model_id="user/trainer", max_steps=1,
                             per_device_train_batch_size=2, report_to=[], use_cpu=True, disable_tqdm=True,
                             save_strategy="no")
    trainer = Trainer(model=_tiny_llama().train(), args=args, train_dataset=train)
    trainer.train()
    trainer.push_to_hub()
    assert {"config.json", "model.safetensors", "README.md", "training_args.bin"} <= set(fake_hub.files("user/trainer"))
    _assert_only_fake_hub_was_used(fake_hub)


# ---------------------------------------------------------------------------------------------- RICOLTrainer
def _ricol_trainer(tmp_path, **overrides):
    from peft import LoraConfig

    from ricol_trl import RICOLConfig, RICOLTrainer
    from ricol_trl.models import make_tiny_model
    from ricol_trl.reflectors import KeyDoorHindsightReflector

    model, tokenizer = make_tiny_model(seed=0)
    values = dict(output_dir=str(tmp_path / "out"), num_iterations=1, episodes_per_iteration=2, num_envs=2,
                  updates_per_iteration=1, max_episode_steps=4, per_device_train_batch_size=2, eval_episodes=0,
                  learning_curve=False, disable_tqdm=True, use_cpu=True, seed=0, report_to="none",
                  hub_model_id="user/ricol", hub_token="hf_dummy_token")
    values.update(overrides)
    return RICOLTrainer(model, args=RICOLConfig(**values), env="keydoor", reflector=KeyDoorHindsightReflector(),
                        processing_class=tokenizer, peft_config=LoraConfig(r=2, lora_alpha=4, target_modules="all-linear"))


def _commit_titles(hub: FakeHub, repo_id: str) -> list[str]:
    return [commit["title"] for commit in reversed(hub.commits(repo_id))][1:]   # after the repo's initial commit


@pytest.mark.parametrize("push_to_hub", [False, True])
def test_ricol_trainer_push_leaves_the_trajectories_out_and_pushes_once(fake_hub, tmp_path, push_to_hub):
    """push_to_hub() with args.push_to_hub (whose save_model() calls push_to_hub again) pushes once,
    and so does save_model(); neither uploads the trajectories, the reflection cache or checkpoints."""
    trainer = _ricol_trainer(tmp_path, push_to_hub=push_to_hub)
    trainer.train()
    out = tmp_path / "out"
    assert (out / "trajectories").is_dir() and list(out.glob("reflections-*.jsonl"))
    trainer.push_to_hub()
    files = fake_hub.files("user/ricol")
    assert {"adapter_model.safetensors", "adapter_config.json", "README.md"} <= set(files)
    assert not any(path.startswith(("trajectories", "reflections", "checkpoint-")) for path in files), sorted(files)
    assert _commit_titles(fake_hub, "user/ricol") == ["End of training"]
    (out / "notes.txt").write_text("changed")   # so that a second push has something to commit
    trainer.save_model()   # with args.push_to_hub it pushes (through push_to_hub), once
    assert _commit_titles(fake_hub, "user/ricol") == ["End of training"] + (["Model save"] if push_to_hub else [])
    assert not trainer._pushing
    _assert_only_fake_hub_was_used(fake_hub)


@pytest.mark.filterwarnings("ignore:It seems that you are about to commit a data file:UserWarning")
def test_ricol_trainer_push_with_trajectories_is_the_trainers_own(fake_hub, tmp_path):
    trainer = _ricol_trainer(tmp_path, push_to_hub=True, hub_push_trajectories=True)
    trainer.train()
    trainer.push_to_hub()
    files = fake_hub.files("user/ricol")
    assert "adapter_model.safetensors" in files
    assert any(path.startswith("trajectories/iteration-0000/") for path in files), sorted(files)
    assert _commit_titles(fake_hub, "user/ricol") == ["End of training"]
    _assert_only_fake_hub_was_used(fake_hub)


# ---------------------------------------------------------------------------------------------- protocol bits
def test_lfs_multipart_upload_and_ranged_download(fake_hub):
    from huggingface_hub import HfApi, HfFileSystem, hf_hub_download

    fake_hub.multipart_chunk_size = 1000
    payload = bytes(range(256)) * 20  # 5120 bytes -> 6 parts
    api = HfApi()
    api.create_repo("user/big")
    api.upload_file(path_or_fileobj=payload, path_in_repo="weights/big.bin", repo_id="user/big")
    assert fake_hub.files("user/big")["weights/big.bin"] == payload
    assert sum(1 for m, p in fake_hub.requests if m == "PUT" and "/part/" in p) == 6

    with open(hf_hub_download("user/big", "weights/big.bin"), "rb") as f:
        assert f.read() == payload
    with HfFileSystem().open("user/big/weights/big.bin", "rb", block_size=512) as f:
        f.seek(4000)
        assert f.read(100) == payload[4000:4100]
    ranges = [r["headers"].get("Range") for r in fake_hub.request_log if r["method"] == "GET"]
    assert any(r and r.startswith("bytes=4000-") for r in ranges)  # ranged read, not a full download
    # every write call to the Hub API carried the (fake) token
    writes = [r for r in fake_hub.request_log if r["method"] == "POST" and (
        r["path"] == "/api/repos/create" or "/preupload/" in r["path"] or "/commit/" in r["path"]
        or r["path"].endswith(".git/info/lfs/objects/batch"))]
    assert len(writes) == 4
    assert all(r["headers"].get("Authorization") == f"Bearer {fake_hub.token}" for r in writes)
    _assert_only_fake_hub_was_used(fake_hub)


def test_non_local_hosts_are_refused(fake_hub):
    import httpx2

    with pytest.raises((httpx2.ConnectError, OSError), match="refusing to resolve non-local host 'huggingface.co'"):
        httpx2.get("https://huggingface.co/api/whoami-v2", timeout=2)
    assert fake_hub.blocked_hosts == ["huggingface.co"]
    fake_hub.blocked_hosts.clear()  # acknowledged, so the fixture does not fail the test at teardown


# ---------------------------------------------------------------------------------------------- restoration
def _hub_settings() -> dict:
    import datasets.config
    import huggingface_hub
    from huggingface_hub import constants, hf_api
    from huggingface_hub.utils import _http

    return {
        "env": {k: os.environ.get(k) for k in ("HF_ENDPOINT", "HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE",
                                               "HF_TOKEN", "HF_HUB_DISABLE_XET", "HF_HUB_CACHE")},
        "hub.ENDPOINT": constants.ENDPOINT,
        "hub.URL_TEMPLATE": constants.HUGGINGFACE_CO_URL_TEMPLATE,
        "hub.HF_HUB_OFFLINE": constants.HF_HUB_OFFLINE,
        "hub.is_offline_mode": huggingface_hub.is_offline_mode(),
        "hub.HF_HUB_DISABLE_XET": constants.HF_HUB_DISABLE_XET,
        "hub.HF_HUB_CACHE": constants.HF_HUB_CACHE,
        "hub.api.endpoint": hf_api.api.endpoint,
        "hub.client_factory": _http._GLOBAL_CLIENT_FACTORY,
        "datasets.HF_ENDPOINT": datasets.config.HF_ENDPOINT,
        "datasets.HF_HUB_OFFLINE": datasets.config.HF_HUB_OFFLINE,
        "datasets.HF_DATASETS_OFFLINE": datasets.config.HF_DATASETS_OFFLINE,
        "socket.getaddrinfo": socket.getaddrinfo,
    }


@pytest.fixture
def settings_restored_after():
    """Requested *before* ``fake_hub``: its teardown runs after the fake hub's teardown."""
    before = _hub_settings()
    yield before
    assert _hub_settings() == before


def test_fixture_restores_offline_settings(settings_restored_after, fake_hub):
    before = settings_restored_after
    if os.environ.get("HF_HUB_OFFLINE") == "1":  # set by tests/conftest.py for the whole suite
        assert before["hub.is_offline_mode"] is True
    inside = _hub_settings()
    assert inside["hub.is_offline_mode"] is False
    assert inside["datasets.HF_HUB_OFFLINE"] is False
    assert inside["hub.ENDPOINT"] == inside["datasets.HF_ENDPOINT"] == fake_hub.url
    assert inside["env"]["HF_HUB_OFFLINE"] == "0"
    # the comparison with `before` happens in settings_restored_after's teardown


def test_activate_context_restores_settings():
    before = _hub_settings()
    with FakeHub() as hub:
        with hub.activate():
            assert _hub_settings()["hub.ENDPOINT"] == hub.url
        assert _hub_settings() == before
