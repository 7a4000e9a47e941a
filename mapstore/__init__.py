"""mapstore: a map of traffic signs kept true to the street from dashcam video and GPS.

The library does the work, one folder per part of the pipeline (docs/architecture.md); the ``mapstore``
command (``mapstore.cli``) only parses arguments, calls one library function and
prints. Every layer lives in one versioned GeoPackage, see :mod:`mapstore.store`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mapstore")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
