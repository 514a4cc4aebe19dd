"""Tests of ricol_trl.trainer.heap: freed heap pages handed back to the operating system."""

from __future__ import annotations

import platform

import pytest
import torch

from ricol_trl.trainer import heap


def resident_mib() -> float:
    with open("/proc/self/status") as handle:
        return next(int(line.split()[1]) for line in handle if line.startswith("VmRSS:")) / 1024


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's malloc_trim")
def test_freed_heap_blocks_leave_the_resident_set_only_when_released():
    assert heap.can_release()
    # 300 MB in blocks of 96 KiB: under glibc's mmap threshold, so they live in the heap; the last
    # block stays allocated, so free() alone cannot shrink the heap from its top
    blocks = [torch.ones(24 * 1024, dtype=torch.float32) for _ in range(3200)]
    keep = blocks[-1]
    filled = resident_mib()
    del blocks
    freed = resident_mib()
    assert filled - freed < 100   # glibc keeps what was freed
    heap.release_freed_memory()
    released = resident_mib()
    assert freed - released > 200, (filled, freed, released)
    assert keep.sum().item() == 24 * 1024   # what is live is untouched


def test_the_memory_profile_charges_every_phase_of_a_tiny_run(tmp_path):
    from benchmark_loader import load_benchmark

    profile = load_benchmark("cost/memory_profile")
    result = profile.main(["--output_dir", str(tmp_path / "run"), "--output", str(tmp_path / "memory.json"), "--",
                           "--model", "tiny", "--num_iterations", "1", "--episodes_per_iteration", "2", "--num_envs", "2",
                           "--max_episode_steps", "4", "--eval_episodes", "2", "--agreement_states", "2",
                           "--per_device_train_batch_size", "2", "--disable_tqdm", "true", "--use_cpu", "true",
                           "--release_memory", "true"])
    assert {"load", "rollout", "reflect", "scoring", "update", "evaluation", "agreement"} <= set(result["phases"])
    assert all(phase["peak_mib"] >= phase["rss_at_start_mib"] > 0 for phase in result["phases"].values())
    assert result["peak_rss_mib"] >= max(phase["peak_mib"] for phase in result["phases"].values())
    assert (tmp_path / "memory.json").is_file()


def test_the_memory_profile_charges_the_starting_phase_even_before_its_first_sample():
    from benchmark_loader import load_benchmark

    profile = load_benchmark("cost/memory_profile")
    with profile.PhaseMemory(interval=60.0) as memory:   # no sample would come for a minute
        with memory.phase("rollout"):
            pass
    assert set(memory.phases) == {"load", "rollout"}
    assert all(entry["samples"] >= 1 and entry["peak_mib"] > 0 for entry in memory.phases.values())
