"""The physics study's memory estimate (issue 34, case 4; ``sims.physics.memory``): a lower bound of
a chunk's arrays, refused in one line that says what fits, before anything compiles."""

from __future__ import annotations

import pytest

from sims.physics import memory

GIB = 2**30


def test_the_default_study_fits_a_laptop_and_the_audits_sizes_do_not():
    need = memory.check_memory(200, 30, 64, 48, 3, available=(8 * GIB, "test"))
    assert 100 * 2**20 < need < 1 * GIB  # the default 100-trial study: a few hundred MB at least
    with pytest.raises(ValueError, match=r"200 scenes of 100000 segments .* need at least .* GiB at once; "
                                         r"test has 8 GiB: what fits is .*--segments \d+"):  # fmt: skip
        memory.check_memory(200, 100_000, 64, 48, 3, available=(8 * GIB, "test"))
    with pytest.raises(ValueError, match=r"views of 100000 x 100000 pixels .*--width \d+ --height \d+"):
        memory.check_memory(200, 30, 100_000, 100_000, 3, available=(8 * GIB, "test"))


def test_what_fits_does_fit():
    have = 2 * GIB
    with pytest.raises(ValueError) as e:
        memory.check_memory(2000, 3000, 640, 480, 3, available=(have, "test"))
    message = str(e.value)
    assert "\n" not in message
    batch = int(message.split("--batch ")[1].split()[0])
    assert (
        memory.memory_needed(batch, 3000, 640, 480, 3)
        <= have
        < memory.memory_needed(batch + 1, 3000, 640, 480, 3)
    )


def test_unknown_or_enough_memory_passes_and_the_machine_is_asked():
    assert memory.check_memory(10**6, 10**5, 10**4, 10**4, available=(None, "unknown")) > 0
    have, where = memory.memory_available()
    assert have is None or (have > 0 and where)
    memory.check_memory(2, 8, 16, 12, 3)  # the tests' tiny study fits this machine
