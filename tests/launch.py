"""Run a script as a 2-process ``accelerate launch`` (DDP over gloo on the CPU), for the tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def launch_two_processes(script: str | os.PathLike, *args: str, timeout: float = 600) -> tuple[subprocess.CompletedProcess, float]:
    """``accelerate launch`` of ``script args`` on 2 processes; the result and its seconds.

    accelerate's ``--cpu`` launches one process; ``--multi_gpu`` starts torchrun, and
    ``use_cpu=True`` then makes the Trainer run DDP over gloo on the CPU. The launch runs in a
    session of its own, so past ``timeout`` every process of it is killed (``TimeoutExpired`` is
    raised) and none is left behind.
    """
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    command = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
               "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
               "--main_process_port", str(free_port()), str(script), *args]
    started = time.monotonic()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                               cwd=str(ROOT), start_new_session=True)
    try:
        stdout, stderr = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        raise
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr), time.monotonic() - started
