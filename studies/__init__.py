"""The drivers on top of the library: the ``miil`` command line and the studies it runs.

``cli`` parses a command and hands it to one module here: ``abstract`` and ``physics`` (``miil
study``), ``validate``, ``diagnose``, ``view``. They write results with ``report`` (and ``curves``,
``frames``, ``physics_metrics``). Nothing below this package imports it (docs/architecture.md).
"""

__all__: list[str] = []
