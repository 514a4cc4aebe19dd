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


def test_the_fresh_clone_benchmark_reads_peak_memory_and_times_from_time_verbose(tmp_path):
    from benchmark_loader import load_benchmark

    fresh_clone = load_benchmark("cost/fresh_clone")
    # a real process that holds ~300 MB: /usr/bin/time's peak resident set must see it
    hold = "python3 -c 'import time; b = bytearray(300 * 10**6); b[::4096] = b\"x\" * len(b[::4096]); time.sleep(0.2)'"
    measured = fresh_clone.timed(hold, tmp_path, tmp_path / "job.log")
    assert measured["peak_rss_kb"] > 290_000
    assert 0.2 <= measured["wall_seconds"] < 60 and measured["user_seconds"] >= 0 and measured["system_seconds"] >= 0
    assert "$ python3 -c" in (tmp_path / "job.log").read_text()
    with pytest.raises(RuntimeError, match="job.log"):   # a failing part names the log that holds its output
        fresh_clone.timed("exit 3", tmp_path, tmp_path / "job.log")
    with pytest.raises(ValueError, match="peak_rss_kb"):
        fresh_clone.parse_time_verbose("\tElapsed (wall clock) time (h:mm:ss or m:ss): 1:02:03\n")
    hours = "\n".join(["\tElapsed (wall clock) time (h:mm:ss or m:ss): 1:02:03", "\tUser time (seconds): 2.5",
                       "\tSystem time (seconds): 0.5", "\tMaximum resident set size (kbytes): 1234"])
    assert fresh_clone.parse_time_verbose(hours) == {"wall_seconds": 3723.0, "user_seconds": 2.5,
                                                     "system_seconds": 0.5, "peak_rss_kb": 1234}
