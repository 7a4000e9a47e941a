"""mapstore: a map of traffic signs kept true to the street from dashcam video and GPS.

The library does the work, one folder per part of the pipeline (README: Layout); the ``mapstore``
command (``mapstore.cli``) only parses arguments, calls one library function and
prints. Every layer lives in one versioned GeoPackage, see :mod:`mapstore.store`.
"""

__version__ = "0.1.0"
