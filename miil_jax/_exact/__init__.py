"""Exact inference over set partitions, behind its one face ``miil_jax.exact``.

Private to the engine: other packages import ``miil_jax.exact``, never this package
(``lint-imports`` checks it). The modules import in one direction only:
``enum`` (the partitions, NumPy) <- ``core`` (the traceable passes and ``posterior_summary``)
<- ``em`` (exact EM) <- ``miil_jax.exact``.
"""
