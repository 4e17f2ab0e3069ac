"""One EM cycle's time by batch width: what a trip of the refit's loop costs at each width of a
compacted fit (``em_loops.compaction_widths``), on the counts of an informed study's action.

    python benchmarks/bench_em_cycle.py                    # K = 60, widths 1, 10, 100, default learning
    python benchmarks/bench_em_cycle.py --K 240 --widths 1 20
    PYTHONPATH=OLD_TREE python benchmarks/bench_em_cycle.py   # another version's code, for a ratio

Every trial runs exactly ``--cycles`` cycles (``tol = -1``, so no fit stops early) under plain
``vmap`` (``implementation="edges"``: the list of edges, no compaction), so the time over the cycles
is the loop's cost per trip at that width. Medians over ``--repeats`` calls after compilation.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import em, learning, model


def cycle_seconds(counts, learn: learning.Learning, cycles: int, repeats: int) -> float:
    """Seconds per cycle of ``learn``'s fit on the batch ``counts`` ``(W, K, K, 4)``."""
    method_steps = 3 if learn.method == "squarem" else 1  # EM steps per cycle
    fit = jax.jit(
        jax.vmap(
            lambda c: em.fit_info_traced(
                c,
                learn.start(),
                learn.beta_prior(),
                cycles * method_steps,
                jnp.float32(-1.0),
                method=learn.method,
                pi_update=learn.pi_update,
                labels=learn.labels,
                implementation="edges",
            )
        )
    )
    _, info = jax.block_until_ready(fit(counts))
    done = int(np.min(np.asarray(info.iterations)))
    if done != cycles:
        raise RuntimeError(f"the fit ran {done} cycles, not {cycles}")
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fit(counts))
        times.append(time.perf_counter() - start)
    return float(np.median(times)) / cycles


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--K", type=int, default=60, help="segments")
    parser.add_argument("--widths", type=int, nargs="+", default=[1, 10, 100], help="batch widths")
    parser.add_argument("--action", type=int, default=4, help="the informed study's action whose counts")
    parser.add_argument("--cycles", type=int, default=100, help="cycles per timed call")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per width")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.K < 2 or min(args.widths) < 1 or args.cycles < 1 or args.repeats < 1 or args.action < 0:
        parser.error("--K must be >= 2; --widths, --cycles and --repeats >= 1; --action >= 0")
    import bench_core  # the study states (benchmarks/ is the script's folder)

    states = bench_core.study_states(args.K, max(args.widths), args.action + 1)
    state, pushed, moved = states[args.action]
    counts = jax.vmap(model.update_counts_traced)(state.counts, pushed, moved)
    learn = learning.Learning()
    rows = []
    for width in args.widths:
        seconds = cycle_seconds(counts[:width], learn, args.cycles, args.repeats)
        rows.append({"width": width, "seconds_per_cycle": seconds})
        print(f"K={args.K} width {width}: {1e6 * seconds:.1f} us per cycle", flush=True)
    device = jax.devices()[0]
    result = {
        "device": f"{device.platform}:{device.device_kind}",
        "K": args.K,
        "action": args.action,
        "learning": learn.as_dict(),
        "cycles": args.cycles,
        "rows": rows,
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
