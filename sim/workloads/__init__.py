"""A workload suite of real third-party programs, each watched by a real agent (``qbfd eval --workloads``).

One module per program (:mod:`.redis_server`, :mod:`.postgresql`,
:mod:`.mosquitto_broker`, :mod:`.uvicorn_service` with its ASGI app
:mod:`.asgi_app`); the phases and load in :mod:`.base`; recording in
:mod:`.record`; the offline evaluation through the diagnoser's engine in
:mod:`.evaluate`; the command in :mod:`.suite`. Importing this package opens
and imports nothing else: a program's client libraries load with its module.
"""

from __future__ import annotations

import importlib

#: program name -> "module:class", in the order of the documentation
PROGRAMS = {
    "redis": "qbfd.sim.workloads.redis_server:RedisServer",
    "postgresql": "qbfd.sim.workloads.postgresql:Postgresql",
    "mosquitto": "qbfd.sim.workloads.mosquitto_broker:MosquittoBroker",
    "uvicorn": "qbfd.sim.workloads.uvicorn_service:UvicornService",
}


def program_class(name: str):
    """The :class:`~qbfd.sim.workloads.base.Program` subclass of a program name."""
    module, _, cls = PROGRAMS[name].partition(":")
    return getattr(importlib.import_module(module), cls)
