"""The conflict detector's narrow phase without pruning: every sample pair at every second.

The reference the pruned narrow phase (`conflict.ConflictDetector._narrow`) must equal exactly.
"""

from __future__ import annotations

import numpy as np

from utm_predict.conflict import ConflictDetector


class BruteForceDetector(ConflictDetector):
    def _narrow(self, now, chunked, boxes, i, j, h_sep, v_sep):
        future = chunked.reshape(chunked.shape[0], chunked.shape[1], -1, 3)[:, :, :self.lookahead_steps]
        return self._every_second(now[i], now[j], future[i], future[j], h_sep, v_sep)

    def _every_second(self, now_a, now_b, future_a, future_b, h_sep, v_sep):
        """The pairs that lose separation: their indices, each one's sorted first-loss seconds,
        distances at the closest approach and whether separation is lost now."""
        h_sep2, v_sep2 = h_sep**2, v_sep**2  # (P,)
        gap_now = now_a - now_b  # (P, 3)
        h2_now = gap_now[:, 0] ** 2 + gap_now[:, 1] ** 2
        v2_now = gap_now[:, 2] ** 2
        current = (h2_now < h_sep2) & (v2_now < v_sep2)

        # Coordinate-major copies, so each squared gap (P, Sa, Sb, T) is built from contiguous rows.
        a, b = np.moveaxis(future_a, -1, 0).copy(), np.moveaxis(future_b, -1, 0).copy()

        def squared_gap(axis):
            d = a[axis][:, :, None] - b[axis][:, None]
            return np.multiply(d, d, out=d)

        h2 = squared_gap(0)
        h2 += squared_gap(1)
        v2 = squared_gap(2)
        los = (h2 < h_sep2[:, None, None, None]) & (v2 < v_sep2[:, None, None, None])
        lost = los.any(axis=-1)  # (P, Sa, Sb)
        losing = np.flatnonzero(current | lost.any(axis=(1, 2)))
        current, lost, los = current[losing], lost[losing], los[losing]
        n = len(losing)
        # First second of loss of every sample pair, inf where it never loses separation.
        first_second = np.where(lost, los.argmax(axis=-1) + 1, np.inf).reshape(n, lost.shape[1] * lost.shape[2])
        first_loss = np.sort(first_second, axis=1)
        first_loss[current] = 0.0
        if n == 0:
            nothing = np.zeros(0)
            return losing, first_loss, nothing, nothing, current
        h2, v2 = h2[losing].reshape(n, -1), v2[losing].reshape(n, -1)
        h_sep2, v_sep2 = h_sep2[losing], v_sep2[losing]
        severity = np.maximum(h2 / h_sep2[:, None], v2 / v_sep2[:, None])  # max(h/H, v/V), squared
        closest = severity.argmin(axis=1)
        rows = np.arange(n)
        h2_now, v2_now = h2_now[losing], v2_now[losing]
        later = severity[rows, closest] < np.maximum(h2_now / h_sep2, v2_now / v_sep2)
        min_h = np.sqrt(np.where(later, h2[rows, closest], h2_now))
        min_v = np.sqrt(np.where(later, v2[rows, closest], v2_now))
        return losing, first_loss, min_h, min_v, current
