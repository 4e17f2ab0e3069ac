"""The physics study's world: the PA-10, scenes, camera, push controller, the MJX and the native
MuJoCo engines, the loop of one trial and the batched runner (docs/physics.md)."""

import os as _os

# XLA's CPU runtime can wedge on the physics loop's large vmapped graphs when its Eigen thread pool
# is multi-threaded: every thread parked, 0 % CPU, forever (seen at 200 scenes with jax 0.10.2 on
# 2 cores; a known XLA CPU problem). The flag has to be set before JAX starts its CPU backend,
# which happens at the first computation, after this import in every command and benchmark.
_FLAG = "--xla_cpu_multi_thread_eigen=false"
if "xla_cpu_multi_thread_eigen" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {_FLAG}".strip()
