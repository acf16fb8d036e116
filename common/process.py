"""Child processes that cannot outlive their parent."""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from typing import Callable

_PR_SET_PDEATHSIG = 1


def death_signal_setter(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A ``preexec_fn`` asking the kernel to send ``sig`` to the child when its parent dies.

    Linux only (``PR_SET_PDEATHSIG``); elsewhere None. The kernel sends it when
    the *thread* that forked exits, so spawn from a thread that lives as long
    as the parent (the main thread).
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def set_death_signal() -> None:
        # runs in the child between fork and exec: no locks, nothing but the call
        prctl(_PR_SET_PDEATHSIG, sig)
        if os.getppid() != parent:  # the parent died before the prctl: too late to ask
            os._exit(1)

    return set_death_signal


#: Set by a parent in its child's environment: "<parent pid>:<signal number>".
DIE_WITH_PARENT_ENV = "QBFD_DIE_WITH_PARENT"


def child_env(sig: int = signal.SIGKILL, base: dict[str, str] | None = None) -> dict[str, str]:
    """An environment asking a qbfd child to die with us (see :func:`die_with_parent_from_env`).

    The child sets its own death signal first thing, instead of a
    ``preexec_fn``: forking with a hook is unsafe once threads run (zenoh's),
    and every qbfd process that starts children has them.
    """
    env = dict(os.environ if base is None else base)
    env[DIE_WITH_PARENT_ENV] = f"{os.getpid()}:{int(sig)}"
    return env


def die_with_parent_from_env() -> None:
    """If the parent asked for it, have the kernel kill this process when the parent dies.

    Called at the start of every qbfd entry point. The variable is removed so
    that this process's own children do not inherit a wrong parent pid.
    """
    value = os.environ.pop(DIE_WITH_PARENT_ENV, None)
    if not value or not sys.platform.startswith("linux"):
        return
    try:
        parent_text, sig_text = value.split(":")
        parent, sig = int(parent_text), int(sig_text)
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, sig)
    except (ValueError, OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the prctl: follow it now
        os._exit(1)
