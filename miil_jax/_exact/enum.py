"""Enumeration of set partitions as restricted growth strings (docs/model.md, section 6).

A partition of ``k`` segments is stored as a restricted growth string (RGS): labels
``a_0 ... a_{k-1}`` with ``a_0 = 0`` and ``a_i <= 1 + max(a_0 ... a_{i-1})``. Every
partition has exactly one RGS (blocks are numbered in order of their first segment).

Order: lexicographic in ``(a_0, ..., a_{k-1})``. Row 0 is the partition with one block
(all zeros), the last row the partition into singletons (``0, 1, ..., k-1``). The table is
built level by level: each row of length ``i`` is followed by its ``max + 2`` children
``0 ... max + 1`` in increasing order, which keeps lexicographic order, using only
``np.repeat`` and ``np.arange`` (k = 12, 4,213,597 rows, takes well under a second).

The table is cached (``int8``, read-only; 51 MB at k = 12). ``MAX_K = 12`` is the
largest supported size; larger ``k`` raises ``ValueError`` naming the memory needed.

NumPy only (plus the device copy of ``partition_chunks``); the bottom of the import order
``_exact.enum <- _exact.core <- _exact.fit <- exact``.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

__all__ = [
    "MAX_BELL_K",
    "MAX_K",
    "bell_number",
    "memory_estimate",
    "size_text",
    "set_partitions",
    "edge_index",
    "same_edge_histogram",
    "log_same_edge_histogram",
    "default_chunk",
    "partition_chunks",
    "clear_caches",
]

MAX_K = 12
# Largest k whose Bell number ``bell_number`` computes: the triangle takes k^2 / 2 additions of
# numbers of up to 1,900 digits, 0.15 s at k = 1000 (2-core CPU); k = 10^6 would take days.
MAX_BELL_K = 1000


@functools.cache
def bell_number(k: int) -> int:
    """Number of partitions of ``k`` elements (Bell triangle, exact Python ints), ``k <= MAX_BELL_K``."""
    try:
        whole = int(k) == k and k >= 0
    except (TypeError, ValueError, OverflowError):  # None, a string, NaN, infinity
        whole = False
    if not whole:
        raise ValueError(f"k must be a non-negative integer; got {k!r}")
    k = int(k)
    if k > MAX_BELL_K:
        raise ValueError(
            f"k = {k}: Bell numbers are computed up to k = {MAX_BELL_K} (Bell({MAX_BELL_K}) has 1,928 "
            f"digits); exact inference stops at k = {MAX_K}"
        )
    row = [1]
    for _ in range(int(k)):
        new = [row[-1]]
        for x in row:
            new.append(new[-1] + x)
        row = new
    return row[0]


def size_text(n: int, unit: int = 1) -> str:
    """``n / unit`` as text for any size of Python int (``1.23e+1927``; floats overflow past 1e308)."""
    n, unit = int(n), int(unit)
    whole = n // unit
    if whole < 10**15:
        return f"{n / unit:.3g}"
    digits = str(whole)
    return f"{digits[0]}.{digits[1:3]}e+{len(digits) - 1}"


def memory_estimate(k: int) -> dict:
    """Bytes the exact computations need at ``k <= MAX_BELL_K`` (labels table; dense ``g`` matrix if
    built), exact Python ints."""
    b, e = bell_number(k), k * (k - 1) // 2
    return {
        "partitions": b,
        "labels_bytes": b * k,
        "dense_g_float32_bytes": b * e * 4,
        "gain_work_per_candidate": b * e * 2 ** (k - 1),
    }


def _check_k(k) -> int:
    numeric = isinstance(k, int | float | np.integer | np.floating) and not isinstance(k, bool)
    if not numeric or (isinstance(k, float | np.floating) and not np.isfinite(k)) or int(k) != k or k < 1:
        raise ValueError(f"k must be an integer >= 1; got {k!r}")
    k = int(k)
    if k > MAX_BELL_K:
        raise ValueError(
            f"k = {k} is above the largest supported k = {MAX_K}: Bell({k}) > Bell({MAX_BELL_K}) = "
            f"{size_text(bell_number(MAX_BELL_K))} partitions"
        )
    if k > MAX_K:
        m = memory_estimate(k)
        partitions = f"{m['partitions']:,}" if k <= 25 else size_text(m["partitions"])
        raise ValueError(
            f"k = {k} is above the largest supported k = {MAX_K}: Bell({k}) = {partitions} partitions "
            f"would need {size_text(m['labels_bytes'], 2**30)} GiB for the labels table alone and "
            f"{size_text(m['dense_g_float32_bytes'], 2**30)} GiB for a dense float32 edge matrix"
        )
    return k


@functools.cache
def _enumerate(k: int) -> np.ndarray:
    labels = np.zeros((1, 1), np.int8)
    maxes = np.zeros(1, np.int8)
    for _ in range(1, k):
        n_children = maxes.astype(np.int64) + 2
        parent = np.repeat(np.arange(labels.shape[0]), n_children)
        starts = np.repeat(np.cumsum(n_children) - n_children, n_children)
        child = (np.arange(parent.shape[0]) - starts).astype(np.int8)
        labels = np.concatenate([labels[parent], child[:, None]], axis=1)
        maxes = np.maximum(maxes[parent], child)
    labels.setflags(write=False)
    return labels


def set_partitions(k: int) -> np.ndarray:
    """All partitions of ``k`` segments as restricted growth strings.

    Args:
      k: number of segments, ``1 <= k <= MAX_K``.

    Returns:
      ``(Bell(k), k)`` read-only ``int8`` labels in lexicographic order (module docstring).
    """
    return _enumerate(_check_k(k))


def edge_index(k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(I, J)`` of the ``E = k(k-1)/2`` edges ``i < j`` in row-major order (``np.triu_indices``)."""
    return np.triu_indices(int(k), 1)


@functools.cache
def same_edge_histogram(k: int) -> np.ndarray:
    """``(E + 1,)`` float64: number of partitions with ``s`` same-object edges, ``s = 0..E``.

    The restricted edge prior ``p(G) ∝ pi^s (1 - pi)^(E - s)`` depends on a partition
    only through ``s = sum_b n_b (n_b - 1) / 2``, so its normaliser is a sum over ``E + 1``
    values and the prior's ``pi`` can be fitted cheaply (``_exact.fit``).
    """
    labels = set_partitions(k)
    sizes = np.stack([(labels == b).sum(1) for b in range(k)], axis=1).astype(np.int64)
    s = (sizes * (sizes - 1) // 2).sum(1)
    hist = np.bincount(s, minlength=k * (k - 1) // 2 + 1).astype(np.float64)
    hist.setflags(write=False)
    return hist


@functools.cache
def log_same_edge_histogram(k: int) -> np.ndarray:
    """``(E + 1,)`` float64 ``log same_edge_histogram(k)``, ``-inf`` where no partition has ``s`` edges.

    Read-only, cached; the table behind ``exact.log_edge_prior_normaliser`` and the ``pi``
    update of ``_exact.fit.fit_restricted_pi``.
    """
    hist = same_edge_histogram(k)
    log_hist = np.where(hist > 0, np.log(np.maximum(hist, 1.0)), -np.inf)
    log_hist.setflags(write=False)
    return log_hist


def default_chunk(k: int, width: int, budget: int = 2**22) -> int:
    """Partitions per chunk so that a ``(chunk, width)`` float array has about ``budget`` entries."""
    return int(max(1, min(bell_number(k), budget // max(1, width))))


@functools.lru_cache(maxsize=8)
def partition_chunks(k: int, chunk: int):
    """Device copy of the labels, padded and split: ``(n, chunk, k)`` int8 and ``(n, chunk)`` bool.

    Padding rows repeat the one-block partition and are marked invalid by the mask.
    """
    labels = set_partitions(k)
    b = labels.shape[0]
    n = -(-b // chunk)
    padded = np.zeros((n * chunk, k), np.int8)
    padded[:b] = labels
    valid = np.arange(n * chunk) < b
    return jnp.asarray(padded.reshape(n, chunk, k)), jnp.asarray(valid.reshape(n, chunk))


def clear_caches() -> None:
    """Drops every cached table (host labels, histograms, device chunks), e.g. to time a cold start."""
    for cached in (_enumerate, same_edge_histogram, log_same_edge_histogram, partition_chunks):
        cached.cache_clear()
