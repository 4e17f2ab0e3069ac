"""The engine's count check (``miil_jax._checks.check_counts``) on counts that arrive in a float
narrower than the one they are computed in (issue 34, case 15): ``em.fit`` took float16 counts above
2048, where float16 no longer holds every whole number (they were rounded before the check saw them)."""

from __future__ import annotations

import numpy as np
import pytest

from miil_jax import em, model


def _counts(value, dtype):
    c = np.zeros((3, 3, 4), dtype)
    c[0, 1] = c[1, 0] = [value, value, 0, value]
    return c


@pytest.mark.parametrize("fn", [em.fit, lambda c: model.edge_posterior(c, model.default_params())])
def test_float16_counts_past_their_exact_integers_are_refused(fn):
    with pytest.raises(ValueError, match=r"counts reach 3000 as float16, which holds every whole number only "
                                         r"below 2048"):  # fmt: skip
        fn(_counts(3000, np.float16))
    fn(_counts(2047, np.float16))  # every whole number below 2048 is exact in float16
    fn(_counts(3000, np.float32))  # the same counts as float32 or integers are fine
    fn(_counts(3000, np.int64))
