"""The calling thread's scheduling: read, restore, and real time for a control loop.

Linux applies ``sched_setscheduler(0, ...)`` to the calling thread only, and threads started
afterwards inherit it; so a loop made real-time here leaves the threads started before it
(portal's socket threads, camera readers) at normal priority. Where the OS has no such calls
(not Linux), reading gives None and real time is refused with the reason.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator, Optional, Tuple

#: SCHED_FIFO's priority range on Linux.
MIN_PRIORITY, MAX_PRIORITY = 1, 99


class RealtimeError(OSError):
    """Real-time scheduling was asked for and the OS or its limits refuse it."""


def thread_scheduling() -> Optional[Tuple[int, object]]:
    """The calling thread's policy and parameters (None where the OS has none)."""
    if not hasattr(os, "sched_getscheduler"):
        return None
    return os.sched_getscheduler(0), os.sched_getparam(0)


def restore_thread_scheduling(saved) -> None:
    """Puts back what :func:`thread_scheduling` read, if it changed since."""
    if saved is None:
        return
    now = thread_scheduling()
    if now is None or now[0] != saved[0] or now[1].sched_priority != saved[1].sched_priority:
        os.sched_setscheduler(0, *saved)


@contextlib.contextmanager
def realtime(priority: int) -> Iterator[None]:
    """The calling thread under ``SCHED_FIFO`` at ``priority`` (1–99) inside the block, its
    scheduling restored on leaving; ``priority`` 0 changes nothing. :class:`RealtimeError`
    says why the OS refused (an unprivileged user needs ``CAP_SYS_NICE`` or an ``rtprio``
    limit: ``ulimit -r``, /etc/security/limits.conf)."""
    if priority == 0:
        yield
        return
    if not MIN_PRIORITY <= priority <= MAX_PRIORITY:
        raise RealtimeError(f"real-time priority must be 0 (off) or 1..99, got {priority}")
    saved = thread_scheduling()
    if saved is None or not hasattr(os, "SCHED_FIFO"):
        raise RealtimeError("real-time priority needs Linux's SCHED_FIFO, which this OS lacks")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise RealtimeError(
            f"SCHED_FIFO at priority {priority} refused: run as root, give the interpreter "
            f"CAP_SYS_NICE, or raise this user's rtprio limit to {priority} "
            "(ulimit -r; /etc/security/limits.conf)"
        ) from None
    try:
        yield
    finally:
        restore_thread_scheduling(saved)
