"""The qbfd host agent: one per host, it samples the processes of robot
software components and publishes their observations over zenoh.

Modules: :mod:`agent.rate` (adaptive sampling policy, pure),
:mod:`agent.procfs` (cheap ``/proc`` reads), :mod:`agent.selector` (which
process is a component), :mod:`agent.sampler` (counters into metrics),
:mod:`agent.console` (log and pipe line counting), :mod:`agent.counters`,
:mod:`agent.supervisor` (``--exec`` children), :mod:`agent.config`,
:mod:`agent.service` (the scheduler loop and zenoh), :mod:`agent.cli`.
Importing any of them opens nothing and configures nothing.
"""
