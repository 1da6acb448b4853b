"""Launch a command under torchrun (2 CPU ranks, gloo) for the tests that need ranks."""

from __future__ import annotations

import os
import subprocess
import sys


def single_process_env() -> dict[str, str]:
    """This process's environment without rank variables, one OpenMP thread."""
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    return env


def run_torchrun(
    args: list[str], *, timeout: float = 240, check: bool = True
) -> subprocess.CompletedProcess:
    """``python -m torch.distributed.run --standalone --nproc_per_node 2 ARGS``, one thread
    per rank, outside any rank variables of the calling process.

    Fails the test with the tail of both streams when the launch does not exit 0 (unless
    ``check`` is false), so a failing rank says why (rendezvous, gloo or the script itself).
    """
    env = single_process_env()
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    res = subprocess.run(cmd + args, capture_output=True, text=True, timeout=timeout, env=env)
    assert res.returncode == 0 or not check, (
        f"torchrun exited {res.returncode}\n--- stdout\n{res.stdout[-2000:]}\n"
        f"--- stderr\n{res.stderr[-4000:]}"
    )
    return res
