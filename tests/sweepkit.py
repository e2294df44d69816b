"""Shared pieces of the sweep tests (tests/test_sweeps.py, tests/test_cluster.py)."""

import os
import signal
import time


def sigkill_once(proc, ready, timeout_s=120.0):
    """SIGKILL the subprocess `proc` as soon as `ready()` is true (it must not end before, nor
    take more than `timeout_s`), and wait until it is dead."""
    deadline = time.monotonic() + timeout_s
    try:
        while not ready():
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else proc.returncode
            assert time.monotonic() < deadline, f"not ready within {timeout_s} s"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
