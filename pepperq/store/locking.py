"""Advisory file locks (``flock``) with a bounded wait: the kernel drops them when the holder dies."""

from __future__ import annotations

import fcntl
import time

__all__ = ["flock_within"]


def flock_within(fd: int, wait_s: float, poll_s: float = 0.1) -> bool:
    """Take an exclusive ``flock`` on the open file ``fd``, retrying every ``poll_s`` for up to ``wait_s`` seconds.

    Returns:
        Whether the lock is now held (``False``: another process still holds it after ``wait_s``).
    """
    deadline = time.monotonic() + max(0.0, wait_s)
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)
