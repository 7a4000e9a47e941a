"""The ``mapstore`` command line: thin click commands over the library."""
