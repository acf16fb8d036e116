"""Components the agent starts itself (``--exec``): spawn, relay output, stop.

Each child runs in a session (and process group) of its own, so that the
agent can stop it together with anything it spawned (``killpg``), and a
Ctrl-C in the agent's terminal reaches the agent only, which then stops the
children in order. If the agent itself is killed (SIGKILL, OOM), the kernel
sends the child SIGTERM (``PR_SET_PDEATHSIG``), so no child outlives it.

The child is not restarted when it exits: its exit is the evidence
(``alive`` false) that the diagnoser is there to see.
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

from agent.console import PipeRelay
from common.errors import ConfigError
from common.process import death_signal_setter

__all__ = ["Child", "spawn"]

log = logging.getLogger("qbfd.agent")


def _death_signal_setter() -> Callable[[], None] | None:
    """A pre-exec hook asking the kernel to SIGTERM the child when the agent dies."""
    return death_signal_setter(signal.SIGTERM)


class Child:
    """One supervised child process and the relays of its output."""

    def __init__(self, component: str, argv: list[str], stdout: BinaryIO | None, stderr: BinaryIO | None) -> None:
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
        except OSError as exc:
            raise ConfigError(f"component {component}: cannot start {shlex.join(argv)}: {exc.strerror or exc}") from None
        assert self.process.stdout is not None and self.process.stderr is not None
        self.relays = (
            PipeRelay(self.process.stdout.fileno(), stdout, f"component {component} stdout"),
            PipeRelay(self.process.stderr.fileno(), stderr, f"component {component} stderr"),
        )
        self.pid = self.process.pid
        self._reported_exit = False
        #: set once the agent has asked the child to stop: its exit is then expected
        self.stopping = False
        log.info("component %s: started pid %d: %s", component, self.pid, shlex.join(argv))

    @property
    def lines(self) -> int:
        """Lines the child has written so far, stdout and stderr together."""
        return self.relays[0].lines + self.relays[1].lines

    def poll(self) -> int | None:
        """The exit code once the child has exited (it is reaped then), else None."""
        code = self.process.poll()
        if code is not None and not self._reported_exit:
            self._reported_exit = True
            how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
            level = logging.INFO if self.stopping else logging.WARNING
            log.log(level, "component %s: pid %d %s", self.component, self.pid, how)
        return code

    def signal_group(self, signum: int) -> None:
        """Send ``signum`` to the child's process group (the child and what it spawned)."""
        try:
            os.killpg(self.pid, signum)
        except ProcessLookupError:
            pass  # the whole group is gone already
        except PermissionError:
            # the child changed its group or uid; signal it alone
            try:
                self.process.send_signal(signum)
            except ProcessLookupError:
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
    """Start ``argv`` as component ``component``, its output passed through the agent's."""
    return Child(component, argv, _binary(sys.stdout), _binary(sys.stderr))


def _binary(stream: object) -> BinaryIO | None:
    return getattr(stream, "buffer", None)
