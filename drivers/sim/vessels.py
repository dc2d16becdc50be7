"""Vessel trees as tapered tubes, and painting them into a label volume.

A vessel is a polyline with a radius per point; a tree is grown by recursive bifurcation
with a seeded generator, so the same seed gives the same tree. Painting works segment by
segment inside each segment's bounding box, which keeps a whole tree at 0.8 mm to a few
tens of milliseconds instead of a pass over the full volume per vessel.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(slots=True)
class Tube:
    """One vessel branch: centre line (n, 3) in mm, radius per point (n,), generation."""

    points: np.ndarray
    radii: np.ndarray
    generation: int = 0

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


@dataclass(slots=True)
class TreeParams:
    """How a tree branches: lengths shrink and radii taper by these factors per generation."""

    generations: int = 3
    length_ratio: tuple[float, float] = (0.55, 0.8)
    radius_ratio: tuple[float, float] = (0.7, 0.85)  # child start radius / parent end radius
    taper: float = 0.85  # end radius / start radius along one branch
    angle_deg: tuple[float, float] = (22.0, 42.0)  # each child's angle off the parent
    wiggle_deg: float = 6.0  # centre-line curvature per step
    step_mm: float = 4.0
    min_radius_mm: float = 1.2
    min_length_mm: float = 6.0
    steer_tries: int = 6


def _perpendicular(d: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random unit vector perpendicular to ``d``."""
    v = rng.standard_normal(3)
    v -= v.dot(d) * d
    n = np.linalg.norm(v)
    if n < 1e-9:
        return _perpendicular(d, rng)
    return v / n


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation of ``v`` about unit ``axis``."""
    return v * np.cos(angle) + np.cross(axis, v) * np.sin(angle) + axis * axis.dot(v) * (1 - np.cos(angle))


def grow_branch(
    rng: np.random.Generator,
    start: np.ndarray,
    direction: np.ndarray,
    length_mm: float,
    radius_mm: float,
    params: TreeParams,
    inside: Callable[[np.ndarray], bool],
    generation: int,
) -> Tube | None:
    """A wiggly, tapering centre line from ``start``; stops where it would leave ``inside``."""
    d = direction / np.linalg.norm(direction)
    n_steps = max(2, int(np.ceil(length_mm / params.step_mm)))
    step = length_mm / n_steps
    pts = [np.asarray(start, dtype=float)]
    for _ in range(n_steps):
        axis = _perpendicular(d, rng)
        d = _rotate(d, axis, np.deg2rad(rng.normal(0.0, params.wiggle_deg)))
        p = pts[-1] + step * d
        if not inside(p):
            # steer: a vessel bends to follow the organ rather than stop at its first contact
            for _ in range(params.steer_tries):
                axis = _perpendicular(d, rng)
                d_try = _rotate(d, axis, np.deg2rad(rng.uniform(15.0, 40.0)))
                if inside(pts[-1] + step * d_try):
                    d, p = d_try, pts[-1] + step * d_try
                    break
            else:
                break
        pts.append(p)
    if len(pts) < 2:
        return None
    points = np.stack(pts)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < params.min_length_mm and generation > 0:
        return None
    radii = radius_mm * (1.0 - (1.0 - params.taper) * s / max(length_mm, 1e-6))
    return Tube(points=points, radii=radii, generation=generation)


def grow_tree(
    rng: np.random.Generator,
    start: np.ndarray,
    direction: np.ndarray,
    length_mm: float,
    radius_mm: float,
    params: TreeParams,
    inside: Callable[[np.ndarray], bool],
    generation: int = 0,
) -> list[Tube]:
    """A branch and, recursively, two children at its end (until ``params.generations``)."""
    trunk = grow_branch(rng, start, direction, length_mm, radius_mm, params, inside, generation)
    if trunk is None:
        return []
    tubes = [trunk]
    if generation >= params.generations:
        return tubes
    end = trunk.points[-1]
    d_end = trunk.points[-1] - trunk.points[-2]
    d_end /= np.linalg.norm(d_end)
    axis = _perpendicular(d_end, rng)
    for sign in (-1.0, 1.0):
        angle = np.deg2rad(rng.uniform(*params.angle_deg)) * sign
        child_dir = _rotate(d_end, axis, angle)
        child_r = trunk.radii[-1] * rng.uniform(*params.radius_ratio)
        if child_r < params.min_radius_mm:
            continue
        child_len = length_mm * rng.uniform(*params.length_ratio)
        tubes += grow_tree(rng, end, child_dir, child_len, child_r, params, inside, generation + 1)
    return tubes


def paint_tubes(
    volume: np.ndarray,
    origin_mm: np.ndarray,
    spacing_mm: float,
    tubes: list[Tube],
    code: int,
    wall_mm: float = 0.0,
    mode: str = "lumen",
) -> None:
    """Write ``code`` into ``volume`` (indexed x, y, z) where a voxel lies in a tube.

    ``mode="lumen"`` paints the inside (distance < r), ``mode="wall"`` paints the shell
    r <= distance < r + wall_mm; paint all walls first, then lumens, so lumens stay open
    where vessels meet.
    """
    shape = np.asarray(volume.shape)
    for tube in tubes:
        for a, b, ra, rb in zip(tube.points[:-1], tube.points[1:], tube.radii[:-1], tube.radii[1:]):
            reach = max(ra, rb) + (wall_mm if mode == "wall" else 0.0)
            lo = np.floor((np.minimum(a, b) - reach - origin_mm) / spacing_mm).astype(int)
            hi = np.ceil((np.maximum(a, b) + reach - origin_mm) / spacing_mm).astype(int) + 1
            lo = np.clip(lo, 0, shape)
            hi = np.clip(hi, 0, shape)
            if np.any(hi <= lo):
                continue
            ax = [origin_mm[i] + spacing_mm * np.arange(lo[i], hi[i]) - a[i] for i in range(3)]
            X = ax[0][:, None, None]
            Y = ax[1][None, :, None]
            Z = ax[2][None, None, :]
            d = b - a
            L2 = float(d.dot(d))
            if L2 < 1e-12:
                continue
            t = np.clip((X * d[0] + Y * d[1] + Z * d[2]) / L2, 0.0, 1.0)
            dist2 = (X - t * d[0]) ** 2 + (Y - t * d[1]) ** 2 + (Z - t * d[2]) ** 2
            r = ra + t * (rb - ra)
            if mode == "wall":
                mask = dist2 < (r + wall_mm) ** 2
            else:
                mask = dist2 < r**2
            sub = volume[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
            sub[mask] = code


def tube_distance_mm(points: np.ndarray, tubes: list[Tube]) -> np.ndarray:
    """Distance from each point (n, 3) to the nearest tube surface (negative inside)."""
    p = np.atleast_2d(np.asarray(points, dtype=float))
    best = np.full(len(p), np.inf)
    for tube in tubes:
        a = tube.points[:-1]
        d = tube.points[1:] - a
        L2 = np.maximum((d * d).sum(axis=1), 1e-12)
        rel = p[:, None, :] - a[None, :, :]
        t = np.clip((rel * d[None]).sum(axis=2) / L2[None], 0.0, 1.0)
        dist = np.linalg.norm(rel - t[..., None] * d[None], axis=2)
        r = tube.radii[:-1][None] + t * (tube.radii[1:] - tube.radii[:-1])[None]
        best = np.minimum(best, (dist - r).min(axis=1))
    return best
