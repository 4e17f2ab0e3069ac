"""Plain-Python oracles of the core model (float64, loops, no vectorisation) and test inputs.

The vectorised engine is checked against these; they are written for clarity, not speed.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def random_counts(rng: np.random.Generator, K: int, max_count: int = 12) -> np.ndarray:
    """Valid symmetric counts (n <= N, m <= M) with zero diagonal, float32."""
    c = np.zeros((K, K, 4))
    for i in range(K):
        for j in range(i + 1, K):
            N = rng.integers(0, max_count + 1)
            M = rng.integers(0, max_count + 1)
            c[i, j] = c[j, i] = (rng.integers(0, N + 1), N, rng.integers(0, M + 1), M)
    return c.astype(np.float32)


def random_params(rng: np.random.Generator):
    from miil_jax.model import Params

    t0 = rng.uniform(0.05, 0.45, 2)
    t1 = rng.uniform(0.55, 0.95, 2)
    return Params(np.array([t0, t1], np.float32), np.float32(rng.uniform(0.1, 0.9)))


def loop_update_counts(counts, pushed, moved):
    c = np.array(counts, dtype=np.float64)
    K = c.shape[0]
    if moved[pushed]:
        for j in range(K):
            if j != pushed:
                for a, b in ((pushed, j), (j, pushed)):
                    c[a, b, 1] += 1
                    c[a, b, 0] += bool(moved[j])
    for i in range(K):
        for j in range(K):
            if i == j or pushed in (i, j):
                continue
            if moved[i] or moved[j]:
                c[i, j, 3] += 1
                c[i, j, 2] += bool(moved[i] and moved[j])
    return c


def _xlogy(x, p):
    return 0.0 if x == 0 else x * math.log(p)


def loop_edge_logits(counts, params):
    """Posterior log-odds of every edge, float64 loops; diagonal +inf."""
    theta = np.asarray(params.theta, np.float64)
    pi = float(params.pi)
    K = counts.shape[0]
    out = np.full((K, K), np.inf)
    for i in range(K):
        for j in range(K):
            if i == j:
                continue
            n, N, m, M = (float(x) for x in counts[i, j])
            ll = []
            for h in (0, 1):
                t0, t1 = theta[h]
                ll.append(_xlogy(n, t0) + _xlogy(N - n, 1 - t0) + _xlogy(m, t1) + _xlogy(M - m, 1 - t1))
            out[i, j] = math.log(pi) + ll[1] - math.log(1 - pi) - ll[0]
    return out


def _sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))


def _log_sigmoid(x):
    return -math.log1p(math.exp(-x)) if x >= 0 else x - math.log1p(math.exp(x))


def loop_edge_posterior(counts, params):
    logits = loop_edge_logits(counts, params)
    K = counts.shape[0]
    return np.array([[1.0 if i == j else _sigmoid(logits[i, j]) for j in range(K)] for i in range(K)])


def _kl(a, b):
    """KL(Bern(sigmoid(a)) || Bern(sigmoid(b))) from log-odds, plain Python."""
    p = _sigmoid(a)
    return p * (_log_sigmoid(a) - _log_sigmoid(b)) + (1 - p) * (_log_sigmoid(-a) - _log_sigmoid(-b))


def loop_kl_sum(logits_new, logits_old):
    K = logits_new.shape[0]
    return sum(_kl(logits_new[i, j], logits_old[i, j]) for i in range(K) for j in range(i + 1, K))


def loop_move_probabilities(q, theta):
    theta = np.asarray(theta, np.float64)
    return q * theta[1, 0] + (1 - q) * theta[0, 0]


def loop_info_gain_enumerate(counts, params):
    """Expected KL by enumerating all 2^(K-1) outcomes of every push (K <= 8)."""
    K = counts.shape[0]
    logits = loop_edge_logits(counts, params)
    r = loop_move_probabilities(loop_edge_posterior(counts, params), params.theta)
    gains = []
    for v in range(K):
        others = [i for i in range(K) if i != v]
        total = 0.0
        for bits in itertools.product((0, 1), repeat=K - 1):
            moved = np.zeros(K, bool)
            moved[v] = True
            prob = 1.0
            for i, b in zip(others, bits, strict=True):
                moved[i] = bool(b)
                prob *= r[v, i] if b else 1 - r[v, i]
            new = loop_edge_logits(loop_update_counts(counts, v, moved), params)
            total += prob * loop_kl_sum(new, logits)
        gains.append(total)
    return np.array(gains)


def loop_info_gain_per_edge(counts, params):
    """Expected KL summed edge by edge over each edge's own outcomes (any K)."""
    K = counts.shape[0]
    logits = loop_edge_logits(counts, params)
    r = loop_move_probabilities(loop_edge_posterior(counts, params), params.theta)

    def post(c):
        return loop_edge_logits(c[None, None].repeat(2, 0).repeat(2, 1), params)[0, 1]

    gains = np.zeros(K)
    for v in range(K):
        for i in range(K):
            for j in range(i + 1, K):
                d = np.array(counts[i, j], np.float64)
                old = logits[i, j]
                if v in (i, j):
                    o = j if v == i else i
                    moved = post(d + (1, 1, 0, 0))
                    still = post(d + (0, 1, 0, 0))
                    gains[v] += r[v, o] * _kl(moved, old) + (1 - r[v, o]) * _kl(still, old)
                else:
                    ri, rj = r[v, i], r[v, j]
                    one = ri * (1 - rj) + rj * (1 - ri)
                    gains[v] += one * _kl(post(d + (0, 0, 0, 1)), old)
                    gains[v] += ri * rj * _kl(post(d + (0, 0, 1, 1)), old)
    return gains
