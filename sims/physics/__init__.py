"""The physics study's world: the PA-10, scenes, camera, push controller, the MJX and the native
MuJoCo engines, the loop of one trial and the batched runner (docs/physics.md).

XLA's CPU runtime can wedge on the physics loop's large vmapped graphs when its Eigen thread pool
is multi-threaded: every thread parked, 0 % CPU, forever (seen at 200 scenes with jax 0.10.2 on
2 cores, in three of three tries; a known XLA CPU problem). XLA reads its flags when JAX is
imported, so `CPU_FLAG` must be in `XLA_FLAGS` before the first `import jax`: the `miil` command,
the physics benchmarks and the tests set it; this package sets it too, which helps only where it
is imported before JAX, and warns where it comes too late.
"""

import os as _os
import sys as _sys
import warnings as _warnings

CPU_FLAG = "--xla_cpu_multi_thread_eigen=false"

if "xla_cpu_multi_thread_eigen" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {CPU_FLAG}".strip()
    if "jax" in _sys.modules:
        _warnings.warn(
            f"sims.physics was imported after JAX without XLA_FLAGS={CPU_FLAG}: on a CPU, large "
            "batches of the physics loop can hang in XLA's thread pool; set it before importing jax",
            RuntimeWarning,
            stacklevel=2,
        )
