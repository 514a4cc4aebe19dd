"""Synchronised forwards (``ricol_trl.synced``): every process makes the same number of forward
passes in each phase, so a model whose parameters are sharded (FSDP, ZeRO-3) does not hang when
the processes' work differs.

The sharded runs are real: two processes over gloo on the CPU, a tiny LoRA model sharded by
torch's FSDP2 ``fully_shard`` (``tests/sharded_worker.py``), RICOL's rollout, scoring and update
with unequal work per process. The trainer's own runs are DDP (accelerate turns FSDP into a
sharded engine only on accelerators), with the synchronisation forced on, and count each
process's forwards."""

from __future__ import annotations

import json

import pytest
import torch

from launch import launch_two_processes
from ricol_trl import RICOLConfig
from ricol_trl.models import make_tiny_model
from ricol_trl.synced import SyncedForwards, forwards_synced, is_sharded

pytestmark = pytest.mark.slow


def _ranks(folder) -> list[dict]:
    return [json.loads((folder / f"rank{r}.json").read_text()) for r in (0, 1)]


def test_fully_sharded_phases_match_the_unsharded_model_when_synchronised(tmp_path):
    result, _ = launch_two_processes("tests/sharded_worker.py", str(tmp_path), "on", timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = _ranks(tmp_path)
    assert all(r["sharded"] and r["phases"] == ["rollout", "scoring", "update"] for r in ranks)
    # the remembered "not sharded" of the model before fully_shard does not outlive the sharding
    assert all(not r["whole_before_sharding"] and r["whole_after_sharding"] for r in ranks)
    for phase in ("rollout", "scoring", "update"):
        own = [r[phase]["forwards"] for r in ranks]
        assert own[0] != own[1], f"{phase}: the two processes' work should differ"
        # every process made as many forwards as the other, its own and padding together
        assert ranks[0][phase]["forwards"] + ranks[0][phase]["padding"] == \
            ranks[1][phase]["forwards"] + ranks[1][phase]["padding"]
    assert ranks[0]["rollout"]["steps"] < ranks[1]["rollout"]["steps"]
    # sharded, the model computes what it computes alone: same actions, scores and gradient
    assert all(r["rollout"]["same_actions"] and r["rollout"]["max_logprob_gap"] < 1e-5 for r in ranks)
    assert all(r["scoring"]["max_gap"] < 1e-5 for r in ranks)
    assert all(r["update"]["max_grad_gap"] < 1e-6 for r in ranks)
    assert ranks[0]["update"]["grad_norm"] > 0


def test_without_synchronisation_the_sharded_run_hangs_until_the_timeout(tmp_path):
    result, seconds = launch_two_processes("tests/sharded_worker.py", str(tmp_path), "off", timeout=300)
    assert result.returncode != 0
    assert "Timed out" in result.stderr   # the process group's 20 s timeout ended the wait
    finished = [json.loads(p.read_text())["phases"] if p.exists() else [] for p in
                (tmp_path / "rank0.json", tmp_path / "rank1.json")]
    assert "update" not in finished[0] + finished[1]   # neither got through all three phases
    assert "rollout" not in finished[1]                # the longer rollout never ended


def test_one_process_runs_the_context_as_a_no_op():
    model, _ = make_tiny_model()
    calls = []
    model.register_forward_pre_hook(lambda module, args: calls.append(1))
    with SyncedForwards(model, torch.tensor([[1]])) as synced:
        assert not synced.active and not forwards_synced(model)
        model(input_ids=torch.tensor([[1, 2]]))
    assert (synced.forwards, synced.padding, len(calls)) == (0, 0, 1)
    assert not is_sharded(model)


def test_the_remembered_answer_follows_parameters_tagged_in_place():
    # ZeRO-3 partitions the parameters where they are and tags each with ``ds_id``: the same
    # module and parameter objects, so the remembered "not sharded" must be asked again
    model, _ = make_tiny_model()
    assert not forwards_synced(model)
    for parameter in model.parameters():
        parameter.ds_id = 0
    assert forwards_synced(model)


def test_the_padding_input_must_be_one_row_of_tokens():
    model, _ = make_tiny_model()
    with pytest.raises(ValueError, match=r"shape \[1, n >= 1\]"):
        SyncedForwards(model, torch.tensor([1, 2]))
    with pytest.raises(ValueError, match=r"shape \[1, n >= 1\]"):
        SyncedForwards(model, torch.zeros(1, 0, dtype=torch.long))


def test_synced_forwards_setting_is_checked():
    with pytest.raises(ValueError, match="synced_forwards must be True, False or None"):
        RICOLConfig(output_dir="unused", synced_forwards="yes")


TRAIN_SCRIPT = """
import json, os, sys, torch
torch.set_num_threads(1)
from peft import LoraConfig
from ricol_trl import RICOLConfig, RICOLTrainer
from ricol_trl.models import make_tiny_model
from ricol_trl.reflectors import KeyDoorHindsightReflector
out, synced, iterations, resume = sys.argv[1], sys.argv[2] == "on", int(sys.argv[3]), sys.argv[4] == "resume"
model, tokenizer = make_tiny_model()
args = RICOLConfig(output_dir=out, num_iterations=iterations, episodes_per_iteration=3, num_envs=1,
                   updates_per_iteration=2, per_device_train_batch_size=2, max_episode_steps=6, eval_episodes=3,
                   eval_max_episode_steps=6, disable_tqdm=True, use_cpu=True, learning_rate=5e-3,
                   save_strategy="steps", save_steps=2, synced_forwards=synced, report_to=[])
trainer = RICOLTrainer(model, args=args, env="keydoor", reflector=KeyDoorHindsightReflector(),
                       processing_class=tokenizer, peft_config=LoraConfig(r=4, target_modules="all-linear"))
forwards = []
trainer.model.register_forward_pre_hook(lambda module, inputs: forwards.append(1))
trainer.train(resume_from_checkpoint=True if resume else None)
metrics = trainer.evaluate()
lora = {n: p.detach().sum().item() for n, p in trainer.model.named_parameters() if "lora_" in n}
with open(os.path.join(out, f"rank{args.process_index}-{iterations}.json"), "w") as f:
    json.dump({"synced": trainer.synced.on, "forwards": len(forwards), "memo": trainer.scorer.memo is not None,
               "episodes": metrics["eval_episodes"], "lora": lora}, f)
torch.distributed.destroy_process_group()   # left to the interpreter's exit, gloo's threads can abort the process
"""


def _train(tmp_path, mode: str, iterations: int, resume: bool) -> list[dict]:
    script = tmp_path / "train.py"
    script.write_text(TRAIN_SCRIPT)
    result, _ = launch_two_processes(script, str(tmp_path / "out"), mode, str(iterations),
                                     "resume" if resume else "fresh", timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return [json.loads((tmp_path / f"out/rank{r}-{iterations}.json").read_text()) for r in (0, 1)]


def test_trainer_processes_make_equal_forwards_when_synchronised_and_resume(tmp_path):
    first = _train(tmp_path, "on", 1, resume=False)
    assert all(r["synced"] and not r["memo"] for r in first)
    assert first[0]["forwards"] == first[1]["forwards"]
    assert all(r["episodes"] == 3 for r in first)   # 2 and 1 evaluation episodes, summed
    resumed = _train(tmp_path, "on", 2, resume=True)
    assert resumed[0]["forwards"] == resumed[1]["forwards"]
    assert resumed[0]["lora"] == pytest.approx(resumed[1]["lora"], abs=1e-5)   # data parallel still
    saved = sorted(p.name for p in (tmp_path / "out/trajectories").iterdir())
    assert saved == ["iteration-0000-rank0", "iteration-0000-rank1", "iteration-0001-rank0", "iteration-0001-rank1"]


def test_trainer_processes_forward_unequally_without_synchronisation(tmp_path):
    ranks = _train(tmp_path, "off", 1, resume=False)
    assert not any(r["synced"] for r in ranks)
    assert ranks[0]["forwards"] != ranks[1]["forwards"]   # what a sharded engine could not survive
