"""Shared test set-up: CPU only, strict JAX, and fixtures (the oracles are in ``oracles.py``)."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import chex  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# As strict as equinox's tests: no silent rank promotion (an implicit broadcast of (K,) against
# (K, K) is a bug here more often than not).
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(scope="module")
def mjx_rank_promotion():
    """Allows rank promotion for the test: MuJoCo MJX's own code broadcasts (3, 3) against (3,)
    implicitly, so every test that traces MJX (``sims.physics``) runs under 'allow'."""
    with jax.numpy_rank_promotion("allow"):
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(20121007)


@pytest.fixture
def traced_at_most(monkeypatch):
    """``traced_at_most(module, "f_traced", n)``: from now on, tracing ``module.f_traced`` more
    than ``n`` times fails the test (``chex.assert_max_traces``).

    A checked entry point ``f`` jits a private wrapper that calls ``f_traced`` by name, so the
    count covers every compilation of ``f``. Call ``f`` on shapes no other test uses first (a
    compilation cached by an earlier test is not counted).
    """

    def install(module, name: str, n: int = 1):
        monkeypatch.setattr(module, name, chex.assert_max_traces(getattr(module, name), n=n))

    chex.clear_trace_counter()  # chex counts per call site, across tests
    yield install
    chex.clear_trace_counter()
