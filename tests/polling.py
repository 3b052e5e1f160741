"""Waiting in tests for something another thread or process does."""
from __future__ import annotations

import time


def wait_for(pred, timeout: float = 10.0) -> bool:
    """Whether ``pred()`` came true within ``timeout`` s (polled every 50 ms)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.05)
    return False
