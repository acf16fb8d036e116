"""``qbfd agent`` / ``python -m qbfd.agent``: the host agent's command line.

``add_arguments(parser)`` declares the flags and ``run(args)`` runs the
agent until SIGINT or SIGTERM, returning the exit status: 0 after a clean
stop, 2 for bad configuration (the message names the file or flag, the
field and the value).
"""

from __future__ import annotations

import argparse
import logging
import sys

from qbfd.common import logs, metrics, transport
from qbfd.common.errors import QbfdError
from qbfd.common.argtypes import non_negative_seconds, seconds

__all__ = ["add_arguments", "run"]

EXIT_OK = 0
EXIT_USAGE = 2
# At exit, how long the agent's stdout/stderr may take to accept what is
# queued for them; a stream nobody reads must not hold the exit up.
_FLUSH_TIMEOUT = 1.0

log = logging.getLogger("qbfd.agent")


def _assignment(what: str):
    def parse(text: str) -> tuple[str, str]:
        name, sep, value = text.partition("=")
        if not sep or not name or not value:
            raise argparse.ArgumentTypeError(f"expected NAME={what}, got {text!r}")
        return name, value

    parse.__name__ = f"NAME={what}"  # what argparse shows in its messages
    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``qbfd agent``."""
    parser.add_argument("--config", metavar="FILE.toml", default=None, help="configuration file (TOML)")
    parser.add_argument("--robot", metavar="R", default=None, help="robot this host belongs to")
    components = parser.add_argument_group("components (repeatable; flags add to the configuration file)")
    for flag, what, help_text in (
        ("--watch", "SELECTOR",
         "watch an existing process: pid:N, name:PROCNAME, cmd:REGEX (on the joined command line) or pidfile:PATH"),
        ("--exec", "COMMAND",
         "start and supervise COMMAND (split like a shell); its output is passed through and counted"),
        ("--topic", "KEYEXPR", "count samples per second on a zenoh key expression the component publishes on"),
        ("--input", "KEYEXPR",
         "count samples per second on a zenoh key expression the component subscribes to (its demand)"),
        ("--log", "PATH", "count lines appended to a log file the component writes (survives rotation)"),
    ):
        components.add_argument(
            flag, metavar=f"NAME={what}", type=_assignment(what), action="append", default=[], help=help_text
        )
    rate = parser.add_argument_group("sampling")
    rate.add_argument("--min-interval", metavar="S", type=seconds, default=None, help="fastest sampling interval (default 1.0)")
    rate.add_argument("--max-interval", metavar="S", type=seconds, default=None, help="slowest sampling interval (default 2.0)")
    rate.add_argument(
        "--fast-check", metavar="S", type=non_negative_seconds, default=None,
        help="period of the quick readings between samples that publish a change at once (default 0.25; 0: off)",
    )
    # short forms of --log-level (qbfd.common.logs), which every command takes
    output = parser.add_mutually_exclusive_group()
    output.add_argument("-v", "--verbose", dest="log_level", action="store_const", const="DEBUG",
                        default=argparse.SUPPRESS, help="the same as --log-level DEBUG")
    output.add_argument("-q", "--quiet", dest="log_level", action="store_const", const="WARNING",
                        default=argparse.SUPPRESS, help="the same as --log-level WARNING")
    metrics.add_arguments(parser, example_port=9465)
    transport.add_arguments(parser)


def _log_without_blocking() -> None:
    """Send the log (set up by qbfd.cli, in its format) through the agent's never-blocking stderr.

    It is the same output as the children's stderr: a stalled stderr must
    not stop the loop on a log message either (its thread waits until the
    children are spawned, see run).
    """
    from qbfd.agent.console import LogStream, agent_output

    output = agent_output(sys.stderr, started=False)
    if output is not None:
        logs.set_stream(LogStream(output))


def _raise_descriptor_limit(ceiling: int = 65536) -> None:
    """Raise the soft limit on open descriptors towards the hard one.

    The agent keeps two files open per thread of every component (up to
    256 threads each), which a soft limit of 1024 would cut short. Called
    after the children are spawned, so that they keep the limits they had.
    """
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = ceiling if hard == resource.RLIM_INFINITY else min(hard, ceiling)
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        except (ValueError, OSError) as exc:
            log.debug("descriptor limit stays %d: %s", soft, exc)


def run(args: argparse.Namespace) -> int:
    """Run the agent described by ``args`` until SIGINT/SIGTERM; the exit status."""
    # imported here so that `qbfd --help` does not pay for zenoh start-up
    from qbfd.agent.config import load_config
    from qbfd.agent.console import agent_output, flush_agent_outputs, start_agent_outputs
    from qbfd.agent.service import Agent, StopSignal, stop_children
    from qbfd.agent.supervisor import spawn

    _log_without_blocking()
    agent_output(sys.stdout, started=False)  # for the children's stdout, once they are spawned
    stop = StopSignal()
    stop.install()
    children = {}
    server = None
    try:
        try:
            config = load_config(
                args.config,
                robot=args.robot,
                watch=args.watch,
                exec_=args.exec,
                topics=args.topic,
                inputs=args.input,
                logs=args.log,
                min_interval=args.min_interval,
                max_interval=args.max_interval,
                fast_check=args.fast_check,
            )
            # Children first: their pre-exec hook (death signal) is only safe
            # while this process has one thread, i.e. before zenoh starts.
            for name, spec in config.components.items():
                argv = spec.argv
                if argv is not None:
                    children[name] = spawn(name, argv)
            _raise_descriptor_limit()
            # the writers of the agent's stdout/stderr are threads: started only
            # now, as the children's pre-exec hook needs a single-threaded fork
            start_agent_outputs()
            # a thread too, so only now; bound before zenoh starts, so a port in use is said at once
            server = metrics.MetricsServer.start(args.metrics) if args.metrics else None
            session = transport.open_session("client", connect=args.connect, config_file=args.zenoh_config)
        except QbfdError as exc:
            flush_agent_outputs(_FLUSH_TIMEOUT)  # what was logged before it comes first
            print(f"qbfd agent: error: {exc}", file=sys.stderr, flush=True)
            return EXIT_USAGE
        with session:  # closing the session explicitly: an open one can hang the interpreter at exit
            agent = Agent(config, session, children, stop=stop)
            if server is not None:
                from qbfd.agent.metrics import AgentCollector

                server.registry.register(AgentCollector.of(agent))
            try:
                agent.start()
                agent.run()
            finally:
                agent.close()
        log.info("stopped")
        return EXIT_OK
    finally:
        if server is not None:
            server.close()
        stop_children(children, config.grace_period if children else 0.0, stop)
        stop.close()
        flush_agent_outputs(_FLUSH_TIMEOUT)

