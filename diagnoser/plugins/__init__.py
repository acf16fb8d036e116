"""Registry of diagnosis plug-ins.

Built-in plug-ins are listed here by import path (imported only when asked
for); third-party ones register through the ``qbfd.plugins`` entry-point
group, e.g. in their ``pyproject.toml``::

    [project.entry-points."qbfd.plugins"]
    my_method = "my_package.my_module:MyPlugin"
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any, Mapping

from qbfd.common.compiled import CompiledModel
from qbfd.common.errors import ConfigError
from qbfd.diagnoser.plugins.base import DiagnosisPlugin, PluginEstimate, PluginSettings, check_plugin_estimate

ENTRY_POINT_GROUP = "qbfd.plugins"

BUILTIN: dict[str, str] = {
    "qbfd": "qbfd.diagnoser.plugins.qbfd:QbfdPlugin",
    "qbfd_soft": "qbfd.diagnoser.plugins.qbfd_soft:SoftQbfdPlugin",
    "fault_signature": "qbfd.diagnoser.plugins.fault_signature:FaultSignaturePlugin",
    "mmae": "qbfd.diagnoser.plugins.mmae:MmaePlugin",
}

__all__ = [
    "DiagnosisPlugin", "PluginEstimate", "PluginSettings", "available", "check_plugin_estimate", "create", "plugin_class",
]


def available() -> list[str]:
    """Names of every plug-in that can be created: built-ins, then entry points."""
    names = list(BUILTIN)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in names:
            names.append(ep.name)
    return names


def _import(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def plugin_class(name: str) -> type[DiagnosisPlugin]:
    """The class registered under ``name``; unknown names list what exists."""
    if name in BUILTIN:
        cls = _import(BUILTIN[name])
    else:
        matches = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
        if not matches:
            raise ConfigError(f"unknown plug-in {name!r} (available: {', '.join(available())})")
        try:
            cls = matches[0].load()
        except Exception as exc:  # a broken third-party package must not look like a typo
            raise ConfigError(f"plug-in {name!r} failed to load from {matches[0].value}: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, DiagnosisPlugin)):
        raise ConfigError(f"plug-in {name!r} is not a DiagnosisPlugin subclass: {cls!r}")
    return cls


def create(name: str, model: CompiledModel, settings: Mapping[str, Any] | None = None) -> DiagnosisPlugin:
    """Build the plug-in ``name`` for ``model``; bad settings raise :class:`ConfigError`."""
    return plugin_class(name)(model, settings)
