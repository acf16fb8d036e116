"""The qbfd host agent: one per host, it samples the processes of robot
software components and publishes their observations over zenoh.

Modules: :mod:`qbfd.agent.rate` (adaptive sampling policy, pure),
:mod:`qbfd.agent.procfs` (cheap ``/proc`` reads), :mod:`qbfd.agent.selector` (which
process is a component), :mod:`qbfd.agent.sampler` (counters into metrics),
:mod:`qbfd.agent.console` (log and pipe line counting), :mod:`qbfd.agent.counters`,
:mod:`qbfd.agent.supervisor` (``--exec`` children), :mod:`qbfd.agent.config`,
:mod:`qbfd.agent.service` (the scheduler loop and zenoh), :mod:`qbfd.agent.cli`.
Importing any of them opens nothing and configures nothing.
"""
