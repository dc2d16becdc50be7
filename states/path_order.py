"""The order to visit points on the body in: short transfers, few lifts (a small open TSP).

A move to a point within ``slide_mm`` slides in contact; a farther one lifts off, travels in
the air and touches down again, which costs about as much as ``lift_cost_mm`` of sliding
(measured on the twin: lift-off, the guarded descent and the press to 20 N take 5-8 s, a
slide 10 mm/s). The order starts with a greedy nearest neighbour from where the probe is
and improves it by 2-opt (segment reversals) until no reversal shortens it. On a grid of
targets this walks each inferior-superior column and steps to the next left-right column
in contact, a serpentine, instead of jumping back across the body after every row.
"""

from __future__ import annotations

import numpy as np


def transfer_cost_mm(distance_mm: np.ndarray, slide_mm: float, lift_cost_mm: float) -> np.ndarray:
    """Cost of a move of ``distance_mm``: the distance, plus ``lift_cost_mm`` where it lifts."""
    d = np.asarray(distance_mm, dtype=float)
    return d + np.where(d > slide_mm, lift_cost_mm, 0.0)


def visit_order(start_xy: np.ndarray, points_xy: np.ndarray, slide_mm: float, lift_cost_mm: float = 60.0, max_passes: int = 50) -> list[int]:
    """Indices of ``points_xy`` (n, 2) in the order to visit them from ``start_xy``; ties keep the given order."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    n = len(pts)
    if n <= 1:
        return list(range(n))
    nodes = np.vstack([np.asarray(start_xy, dtype=float).reshape(1, 2), pts])  # node 0: where the probe is
    cost = transfer_cost_mm(np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=2), slide_mm, lift_cost_mm)
    tour = [0]
    left = list(range(1, n + 1))
    while left:
        row = cost[tour[-1], left]
        tour.append(left.pop(int(np.argmin(row))))  # argmin: the first of equals, so ties keep the order
    tour_arr = np.asarray(tour)
    for _ in range(max_passes):
        improved = False
        for i in range(1, n):
            # reverse tour[i..j]: edges (i-1, i) and (j, j+1) become (i-1, j) and (i, j+1); an open end costs nothing
            a, b = tour_arr[i - 1], tour_arr[i]
            c = tour_arr[i + 1 :]
            d = np.append(tour_arr[i + 2 :], -1)
            old = cost[a, b] + np.where(d >= 0, cost[c, np.maximum(d, 0)], 0.0)
            new = cost[a, c] + np.where(d >= 0, cost[b, np.maximum(d, 0)], 0.0)
            gain = old - new
            k = int(np.argmax(gain)) if gain.size else 0
            if gain.size and gain[k] > 1e-9:
                j = i + 1 + k
                tour_arr[i : j + 1] = tour_arr[i : j + 1][::-1].copy()
                improved = True
        if not improved:
            break
    return [int(t) - 1 for t in tour_arr[1:]]


def sweep_order(centres_x_mm: np.ndarray) -> list[int]:
    """Indices of sweeps along one line, each run towards +x, in the order that keeps their transfers short.

    SliceMatch sweeps every target's S mm along x on the line y = p_branch y, always towards +x,
    so a transfer runs from one sweep's end (centre + S/2) to the next one's start (centre -
    S/2): |gap - S| for the next sweep up the line, gap + S for one down it. Ascending centres
    make every transfer |gap - S|, shorter than a sweep; an order of the centres alone
    (:func:`visit_order`) is blind to the direction, and among its near-equal tours one that
    steps down the line pays S more per step and, past ``max_slide_mm``, a lift (seed 6100: a
    1e-13 mm change of the registration swapped the tours, +9 s of SliceMatch's 81 s). Equal
    centres keep the given order. Up the line, overlapping sweeps (whose waypoints lie on one
    grid and are shot once) each add only the waypoints above the last one's.
    """
    return [int(i) for i in np.argsort(np.asarray(centres_x_mm, dtype=float).reshape(-1), kind="stable")]

