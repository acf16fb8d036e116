"""Components the agent starts itself (``--exec``): spawn, relay output, stop.

Each child runs in a session (and process group) of its own, so that the
agent can stop it together with anything it spawned (``killpg``), and a
Ctrl-C in the agent's terminal reaches the agent only, which then stops the
children in order. If the agent itself is killed (SIGKILL, OOM), the kernel
sends the child SIGTERM (``PR_SET_PDEATHSIG``), so no child outlives it.

The child is not restarted when it exits: its exit is the evidence
(``alive`` false) that the diagnoser is there to see. An exited child is
not reaped until the agent stops its children: until then its pid stays
taken (by the zombie), so neither that pid nor the process group of that
number can name an unrelated process when the agent signals the group at
shutdown. Once reaped, a child is never signalled again.
"""

from __future__ import annotations

import logging
import os
import shlex
import signal
import subprocess
import sys
from collections.abc import Callable
from typing import BinaryIO

from qbfd.agent.console import ConsoleOutput, PipeRelay, agent_output
from qbfd.agent.procfs import ProcessGone, Procfs
from qbfd.common.errors import ConfigError
from qbfd.common.process import death_signal_setter

__all__ = ["Child", "spawn"]

log = logging.getLogger("qbfd.agent")

# The exit code of a child reaped by someone else: an exit status is 0-255,
# a signal -1 to -64, so this is neither.
_UNKNOWN_EXIT = -1000


def _death_signal_setter() -> Callable[[], None] | None:
    """A pre-exec hook asking the kernel to SIGTERM the child when the agent dies."""
    return death_signal_setter(signal.SIGTERM)


class Child:
    """One supervised child process and the relays of its output."""

    def __init__(
        self,
        component: str,
        argv: list[str],
        stdout: ConsoleOutput | BinaryIO | None,
        stderr: ConsoleOutput | BinaryIO | None,
        prefix: bytes = b"",
    ) -> None:
        self.component = component
        self.argv = argv
        try:
            # The pre-exec hook is safe here because children are spawned
            # before the zenoh session starts its threads (see agent.cli).
            self.process = subprocess.Popen(  # noqa: S603 (the command is the user's configuration)
                argv,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                start_new_session=True,
                preexec_fn=_death_signal_setter(),
                close_fds=True,
            )
        except (OSError, ValueError) as exc:  # ValueError: a NUL byte in an argument
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            command = shlex.join(argv).replace("\0", "\\0")
            raise ConfigError(f"component {component}: cannot start {command}: {reason}") from None
        assert self.process.stdout is not None and self.process.stderr is not None
        self.relays = (
            PipeRelay(self.process.stdout.fileno(), stdout, f"component {component} stdout", prefix),
            PipeRelay(self.process.stderr.fileno(), stderr, f"component {component} stderr", prefix),
        )
        self.pid = self.process.pid
        self._reported_exit = False
        #: the exit code once the child has exited (it may not be reaped yet)
        self.returncode: int | None = None
        #: set once the child is reaped: its pid may name another process from then on
        self.reaped = False
        #: set once the agent has asked the child to stop: its exit is then expected
        self.stopping = False
        log.info("component %s: started pid %d: %s", component, self.pid, shlex.join(argv))

    @property
    def lines(self) -> int:
        """Lines the child has written so far, stdout and stderr together."""
        return self.relays[0].lines + self.relays[1].lines

    def poll(self) -> int | None:
        """The exit code once the child has exited, else None; an exited child is left unreaped.

        ``waitid(WNOWAIT)`` reads the exit status without reaping: the
        zombie keeps the pid (and the group id) taken until :meth:`reap`.
        """
        if self.returncode is None and not self.reaped:
            try:
                info = os.waitid(os.P_PID, self.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
            except ChildProcessError:
                # reaped behind our back: whatever the pid names now is not ours
                self.reaped = True
                info = None
                self.returncode = self.process.returncode
                if self.returncode is None:
                    self.returncode = _UNKNOWN_EXIT
            if info is not None and info.si_pid == self.pid:
                killed = info.si_code in (os.CLD_KILLED, os.CLD_DUMPED)
                self.returncode = -info.si_status if killed else info.si_status
        code = self.returncode
        if code is not None and not self._reported_exit:
            self._reported_exit = True
            if code == _UNKNOWN_EXIT:
                how = "was reaped elsewhere (exit status unknown)"
            else:
                how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
            level = logging.INFO if self.stopping else logging.WARNING
            log.log(level, "component %s: pid %d %s", self.component, self.pid, how)
        return code

    def reap(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the child to exit and reap it; True once it is reaped."""
        if self.reaped:
            return True
        try:
            code = self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return False
        self.reaped = True
        if self.returncode is None:
            self.returncode = code
        self.poll()  # says how it ended, if not said yet
        return True

    def group_alive(self, procfs: Procfs | None = None) -> bool:
        """Whether a process of the child's group is still running, the leader or what it spawned.

        Read from ``/proc`` rather than with ``killpg(pid, 0)``, which an
        unreaped leader's zombie would answer forever. Only asked while the
        leader is unreaped: the group id cannot have been reused then.
        """
        if self.reaped:
            return False
        if self.poll() is None:
            return True
        procfs = procfs or Procfs()
        try:
            pids = list(procfs.pids())
        except OSError:
            return False
        for pid in pids:
            try:
                stat = procfs.stat(pid)
            except (ProcessGone, OSError, ValueError):
                continue
            if stat.pgrp == self.pid and not stat.dead:
                return True
        return False

    def signal_group(self, signum: int) -> None:
        """Send ``signum`` to the child's process group (the child and what it spawned).

        Never once the child is reaped: the group's number may then be an
        unrelated process's.
        """
        if self.reaped:
            log.debug("component %s: pid %d already reaped; not signalled", self.component, self.pid)
            return
        try:
            os.killpg(self.pid, signum)
        except ProcessLookupError:
            pass  # the whole group is gone already
        except PermissionError:
            # the child changed its group or uid; signal it alone (unreaped,
            # so the pid is still the child's, if only as a zombie)
            try:
                os.kill(self.pid, signum)
            except (ProcessLookupError, PermissionError):
                pass

    def close(self) -> None:
        # the pipe file objects own the descriptors the relays read: close
        # them once, through the file objects
        for relay in self.relays:
            relay.closed = True
        for stream in (self.process.stdout, self.process.stderr):
            if stream is not None:
                try:
                    stream.close()
                except OSError:
                    pass


def spawn(component: str, argv: list[str]) -> Child:
    """Start ``argv`` as component ``component``, its output passed through the agent's (never blocking).

    Each line passed on starts with ``[component] ``: the lines of every
    child and the agent's own log share two streams (one journal under
    systemd), and a child's line cannot pass for a log priority there
    (journald reads a leading ``<N>`` as one).
    """
    return Child(component, argv, agent_output(sys.stdout), agent_output(sys.stderr), f"[{component}] ".encode())
