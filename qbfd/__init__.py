"""qbfd: runtime failure detection and diagnosis for robot software components.

The installed distribution is this one import package. Its floors, each a
folder of the repository: :mod:`qbfd.common` (vocabulary shared by all:
keys, wire schema, model files, zenoh sessions; imports nothing above it),
:mod:`qbfd.agent` and :mod:`qbfd.diagnoser` (the two services),
:mod:`qbfd.sim` (simulated robots, real workloads, the evaluation) and
:mod:`qbfd.bench`. :mod:`qbfd.cli`, the ``qbfd`` command, sits above them all.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("qbfd")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"
