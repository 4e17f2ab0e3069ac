"""The drivers on top of the library: the ``miil`` command line and the studies it runs, in two floors.

The commands: ``cli`` parses a command and hands it to one module here: ``abstract_study`` and
``physics_study`` (``miil study``; ``physics_ray`` runs the physics study's trial pairs as Ray
tasks, over ``cluster``), ``validate``, ``diagnose``, ``view``, ``live``, ``bridge`` and the package
``sweep``; ``options`` and ``seeds`` are the command-line options several of them share.

Beneath them, ``results``: what the commands write and how (``outputs``, ``curves``, ``report``,
``frames``, ``physics_metrics``, ``live_log``, ``live_pictures``, ``sweep_db``, ``sweep_summary``,
``sweep_figures``); it never imports a command. Nothing below this package imports it
(docs/architecture.md).
"""

__all__: list[str] = []
