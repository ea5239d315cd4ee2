"""The conflict detector's broad-phase sweep and narrow phase, compiled with Numba.

Imported by `conflict` on the first detection with candidate pairs, so that
commands which never compare two aircraft (help, a config error) do not load
Numba. Compiled code is cached beside this module or in Numba's user cache;
where neither can be written, it is compiled afresh in each process.
"""

from __future__ import annotations

import numba
import numpy as np


def _compiled(function):
    """`function` compiled, cached on disk where a cache can be written."""
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:  # no writable cache location: compile in memory instead
        return numba.njit(nogil=True)(function)


@numba.njit(inline="always")
def _gap(low_a, high_a, low_b, high_b):
    """Gap between two intervals on one axis, 0.0 where they overlap. Each rounded step is
    monotone, so no two points of the intervals are nearer than it (and a NaN gives NaN, which
    prunes nothing)."""
    gap, other = low_a - high_b, low_b - high_a
    if gap < other:
        gap = other
    return 0.0 if gap < 0.0 else gap


@numba.njit(inline="always")
def _box_gaps2(low_a, high_a, low_b, high_b):
    """Squared horizontal and vertical gaps between two boxes (low, high: (3,))."""
    x = _gap(low_a[0], high_a[0], low_b[0], high_b[0])
    y = _gap(low_a[1], high_a[1], low_b[1], high_b[1])
    z = _gap(low_a[2], high_a[2], low_b[2], high_b[2])
    return x * x + y * y, z * z


def _narrow_pairs(chunked, sample_low, sample_high, low, high, i, j, h_sep2, v_sep2, steps):
    """For the pairs (i, j): the first second of loss of each sample pair (P, S·S), inf where it
    never loses separation; the smallest severity max(h²/H², v²/V²) over the seconds compared
    and the squared distances where it first comes in (sample a, sample b, second) order (P,);
    and the number of (pair, sample pair, second) distances computed.

    chunked: (A, S, chunks, chunk seconds, 3) samples; sample_low, sample_high: (A, S, chunks, 3)
    boxes of each sample's chunk; low, high: (A, chunks, 3) boxes of all of an aircraft's samples.

    Exact pruning: a chunk whose boxes keep the severity above 1 holds no loss of separation and
    no closest approach that counts (a losing pair's is at most 1), so it is skipped. Past a sample
    pair's first loss, a chunk is compared only where its boxes allow a severity under the
    pair's smallest so far; visiting in (sample a, sample b, second) order, a strictly smaller
    severity is the only one that could replace it.
    """
    p, s, chunks, chunk_s = len(i), chunked.shape[1], chunked.shape[2], chunked.shape[3]
    first = np.full((p, s * s), np.inf)
    best, best_h2, best_v2 = np.full(p, np.inf), np.full(p, np.inf), np.full(p, np.inf)
    near = np.empty(chunks, dtype=np.bool_)
    checks = 0
    for q in range(p):
        a, b, h2_sep, v2_sep = i[q], j[q], h_sep2[q], v_sep2[q]
        any_near = False
        for c in range(chunks):
            h2, v2 = _box_gaps2(low[a, c], high[a, c], low[b, c], high[b, c])
            near[c] = not (h2 / h2_sep > 1.0 or v2 / v2_sep > 1.0)
            any_near |= near[c]
        if not any_near:
            continue
        least, least_h2, least_v2 = np.inf, np.inf, np.inf
        for sa in range(s):
            for sb in range(s):
                lost = False
                for c in range(chunks):
                    if not near[c]:
                        continue
                    h2, v2 = _box_gaps2(sample_low[a, sa, c], sample_high[a, sa, c],
                                        sample_low[b, sb, c], sample_high[b, sb, c])
                    h_bound, v_bound = h2 / h2_sep, v2 / v2_sep
                    if h_bound > 1.0 or v_bound > 1.0:
                        continue
                    may_lose = not lost and not (h2 >= h2_sep or v2 >= v2_sep)
                    if not may_lose and (h_bound >= least or v_bound >= least):
                        continue
                    start = c * chunk_s
                    stop = min(start + chunk_s, steps)
                    for t in range(stop - start):
                        dx = chunked[a, sa, c, t, 0] - chunked[b, sb, c, t, 0]
                        dy = chunked[a, sa, c, t, 1] - chunked[b, sb, c, t, 1]
                        dz = chunked[a, sa, c, t, 2] - chunked[b, sb, c, t, 2]
                        h2 = dx * dx + dy * dy
                        v2 = dz * dz
                        if not lost and h2 < h2_sep and v2 < v2_sep:
                            first[q, sa * s + sb] = start + t + 1.0
                            lost = True
                        severity_h, severity_v = h2 / h2_sep, v2 / v2_sep
                        if severity_h < least and severity_v < least:
                            least = severity_h if severity_h > severity_v else severity_v
                            least_h2, least_v2 = h2, v2
                    checks += stop - start
        best[q], best_h2[q], best_v2[q] = least, least_h2, least_v2
    return first, best, best_h2, best_v2, checks


narrow_pairs = _compiled(_narrow_pairs)


def _box_pairs(centre, half, widest, order):
    """Index pairs (i < j) of the boxes (centre, half: (N, 3)) within `widest` of each other on
    every axis, |centre_i - centre_j| <= half_i + half_j + widest, found by a sweep along x over
    the boxes in `order` (sorted by centre x). Counted in one sweep, written in a second."""
    n = len(order)
    reach_x = half[:, 0].max() + widest
    pairs = np.empty((0, 2), dtype=np.int64)
    for write in (False, True):
        count = 0
        for start in range(n):
            p = order[start]
            # A little beyond the exact bound, so rounding never ends the sweep before a near box.
            stop_x = centre[p, 0] + (half[p, 0] + reach_x) * (1.0 + 1e-9) + 1e-9 * abs(centre[p, 0])
            for k in range(start + 1, n):
                q = order[k]
                if centre[q, 0] > stop_x:
                    break
                near = True
                for axis in range(3):
                    if not abs(centre[p, axis] - centre[q, axis]) <= half[p, axis] + half[q, axis] + widest:
                        near = False
                        break
                if near:
                    if write:
                        pairs[count, 0], pairs[count, 1] = min(p, q), max(p, q)
                    count += 1
        if not write:
            pairs = np.empty((count, 2), dtype=np.int64)
    return pairs


box_pairs = _compiled(_box_pairs)
