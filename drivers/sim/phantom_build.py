"""The phantom's builder: one seed's anatomy, drawn step by step into a tissue label volume.

:func:`build_anatomy` runs the steps in a fixed order on one random stream (seeded by the
seed), so a seed always gives the same patient: the body and its fat, the liver's lobes,
the IVC, the three hepatic-vein trees, the portal tree, the aorta, the painted vessels, the
spine and the ribs. :func:`liverfsm.drivers.sim.phantom.make_phantom` wraps the result.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from liverfsm.drivers.sim.phantom_anatomy import Ellipsoid, HVLabel, LiverShape, PhantomSpec, Range, Tissue, body_surface_z
from liverfsm.drivers.sim.vessels import Tube, TreeParams, grow_branch, grow_tree, paint_tubes


@dataclass
class Anatomy:
    """One seed's drawn anatomy: the label volume on its grid and the shapes it was painted from."""

    labels: np.ndarray  # (nx, ny, nz) uint8 Tissue codes
    origin_mm: np.ndarray
    spacing_mm: float
    liver: LiverShape
    vessels: dict[HVLabel, list[Tube]]
    confluence_mm: np.ndarray
    fat_mm: float


@dataclass
class _Grid:
    """The CT grid in the phantom frame: the body plus a margin."""

    lo: np.ndarray
    s: float
    shape: tuple[int, ...]
    xs: np.ndarray
    ys: np.ndarray
    zs: np.ndarray

    @classmethod
    def of(cls, spec: PhantomSpec) -> _Grid:
        s = spec.ct_spacing_mm
        m = spec.ct_margin_mm
        lo = np.array([-spec.length_mm / 2 - m, -spec.width_mm / 2 - m, -m])
        hi = np.array([spec.length_mm / 2 + m, spec.width_mm / 2 + m, spec.height_mm + m])
        shape = tuple(int(v) for v in np.ceil((hi - lo) / s).astype(int) + 1)
        xs, ys, zs = (lo[i] + s * np.arange(shape[i]) for i in range(3))
        return cls(lo, s, shape, xs, ys, zs)


@dataclass
class _Liver:
    """The liver's draws: where the HVs meet the IVC (x_c), the IVC, and the liver's shape."""

    x_c: float
    ivc_y: float
    ivc_z: float
    ivc_r: float
    shape: LiverShape


def build_anatomy(seed: int, spec: PhantomSpec) -> Anatomy:
    """Draw the phantom of ``seed`` (the steps' order is the random stream's: never reorder them)."""
    rng = np.random.default_rng([int(seed), 1977])
    g = _Grid.of(spec)
    vol = np.zeros(g.shape, dtype=np.uint8)
    top, body, fat_mm = _paint_body(spec, rng, g, vol)
    liver = _draw_liver(spec, rng)
    inside_liver = _paint_liver(spec, g, vol, liver.shape, top, fat_mm)
    ivc_x = np.linspace(-spec.length_mm / 2 - spec.ct_margin_mm, spec.length_mm / 2 + spec.ct_margin_mm, 40)
    ivc = _ivc(rng, liver, ivc_x)
    hv, confluence = _hepatic_veins(spec, rng, liver, inside_liver)
    portal = _portal(spec, rng, liver, inside_liver)
    spine_z = _uniform(rng, spec.spine_z_mm)
    aorta_pts = np.stack([ivc_x, np.full_like(ivc_x, 22.0), np.full_like(ivc_x, spine_z + 27.0)], axis=1)
    aorta = [Tube(points=aorta_pts, radii=np.full(len(aorta_pts), 10.0))]
    _paint_vessels(spec, g, vol, hv, ivc, aorta, portal)
    _paint_bones(spec, rng, g, vol, body, spine_z, liver.x_c)
    vol[~body] = Tissue.AIR
    vessels: dict[HVLabel, list[Tube]] = {HVLabel.IVC: ivc, **hv, HVLabel.PORTAL: portal}
    return Anatomy(vol, g.lo, g.s, liver.shape, vessels, confluence, fat_mm)


def _paint_body(
    spec: PhantomSpec, rng: np.random.Generator, g: _Grid, vol: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Body and subcutaneous fat from the heightfield; (top surface, body mask, fat depth)."""
    top = body_surface_z(spec, g.xs[:, None], g.ys[None, :])
    top = np.nan_to_num(top, nan=-1.0).astype(np.float32)
    zz = g.zs.astype(np.float32)[None, None, :]
    body = (zz < top[:, :, None]) & (zz >= 0)
    fat_mm = _uniform(rng, spec.fat_mm)
    vol[body] = Tissue.BODY
    vol[body & (zz > top[:, :, None] - fat_mm)] = Tissue.FAT
    return top, body, fat_mm


def _draw_liver(spec: PhantomSpec, rng: np.random.Generator) -> _Liver:
    """The anatomy's draws: the confluence's x, the IVC, and three wobbling ellipsoid lobes."""
    x_c = _uniform(rng, spec.confluence_x_mm)
    dome = _uniform(rng, spec.dome_above_confluence_mm)
    ivc_y, ivc_z = _uniform(rng, spec.ivc_y_mm), _uniform(rng, spec.ivc_z_mm)
    ivc_r = _uniform(rng, spec.ivc_radius_mm)
    sc = _uniform(rng, spec.liver_scale) * rng.uniform(0.96, 1.04, size=3)
    rx1 = 80.0 * sc[0]
    lobes = [
        Ellipsoid(np.array([x_c - dome + rx1, ivc_y - 40.0, ivc_z + 22.0]), np.array([rx1, 68.0, 58.0]) * [1, sc[1], sc[2]]),
        Ellipsoid(np.array([x_c + 30.0, ivc_y + 45.0, ivc_z + 50.0]), np.array([55.0, 62.0, 30.0]) * sc),
        Ellipsoid(np.array([x_c + 25.0, ivc_y + 5.0, ivc_z + 15.0]), np.array([45.0, 35.0, 35.0]) * sc),
    ]
    wobble = [
        (rng.uniform(2.0, 4.0), rng.uniform(0.02, 0.06, size=3), rng.uniform(0, 2 * np.pi, size=3)) for _ in range(3)
    ]
    return _Liver(x_c, ivc_y, ivc_z, ivc_r, LiverShape(lobes=lobes, wobble=wobble))


def _paint_liver(
    spec: PhantomSpec, g: _Grid, vol: np.ndarray, liver: LiverShape, top: np.ndarray, fat_mm: float
) -> Callable[..., bool]:
    """The liver inside its bounding box, behind the abdominal wall; returns the inside test
    the vessel trees grow with."""
    lo, s, shape, xs, ys, zs = g.lo, g.s, g.shape, g.xs, g.ys, g.zs
    lobes = liver.lobes
    bb_lo = np.min([e.centre - e.radii for e in lobes], axis=0) - 6
    bb_hi = np.max([e.centre + e.radii for e in lobes], axis=0) + 6
    i0 = np.clip(np.floor((bb_lo - lo) / s).astype(int), 0, shape)
    i1 = np.clip(np.ceil((bb_hi - lo) / s).astype(int) + 1, 0, shape)
    sl = tuple(slice(i0[k], i1[k]) for k in range(3))
    fx = xs[sl[0]].astype(np.float32)[:, None, None]
    fy = ys[sl[1]].astype(np.float32)[None, :, None]
    fz = zs[sl[2]].astype(np.float32)[None, None, :]
    wall = max(spec.liver_depth_min_mm, fat_mm + 5.0)
    liver_mask = (liver.field(fx, fy, fz) < 0) & (fz < top[sl[0], sl[1]][:, :, None] - wall) & (fz > 2.0)
    sub = vol[sl]
    sub[liver_mask] = Tissue.LIVER

    def top_at(p: np.ndarray) -> float:
        return float(np.nan_to_num(body_surface_z(spec, p[0], p[1]), nan=-1.0))

    def inside_liver(p: np.ndarray, margin: float = 3.0) -> bool:
        return bool(liver.field(p[0], p[1], p[2]) < -margin) and p[2] < top_at(p) - wall - margin

    return inside_liver


def _ivc(rng: np.random.Generator, liver: _Liver, ivc_x: np.ndarray) -> list[Tube]:
    """The IVC: along x, rising a little toward the heart superior of the dome."""
    ivc_pts = np.stack(
        [
            ivc_x,
            liver.ivc_y + 2.0 * np.sin(ivc_x / 60.0 + rng.uniform(0, 6.28)),
            liver.ivc_z + 0.18 * np.clip(liver.x_c - 10.0 - ivc_x, 0.0, None),
        ],
        axis=1,
    )
    return [Tube(points=ivc_pts, radii=np.full(len(ivc_pts), liver.ivc_r))]


def _hepatic_veins(
    spec: PhantomSpec, rng: np.random.Generator, liver: _Liver, inside_liver: Callable[..., bool]
) -> tuple[dict[HVLabel, list[Tube]], np.ndarray]:
    """Hepatic veins: roots on the IVC's anterior wall at x_c, fanning anteriorly; (trees, confluence)."""
    hv: dict[HVLabel, list[Tube]] = {}
    roots = []
    dirs = {
        HVLabel.RHV: ([0.28, -0.80, 0.52], [0.0, -0.75, 0.66]),
        HVLabel.MHV: ([0.32, -0.08, 0.94], [0.0, 0.05, 1.0]),
        HVLabel.LHV: ([0.28, 0.78, 0.56], [0.0, 0.6, 0.8]),
    }
    ivc_r = liver.ivc_r
    c_ivc = np.array([liver.x_c, liver.ivc_y, liver.ivc_z])
    for label, (d, root_dir) in dirs.items():
        d = _unit(np.asarray(d) + rng.normal(0, 0.08, size=3))
        root = c_ivc + (ivc_r - 1.0) * _unit(root_dir) + np.array([rng.normal(0, 2.0), 0, 0])
        roots.append(root)
        gens = int(rng.integers(spec.hv_generations[0], spec.hv_generations[1] + 1))
        params = TreeParams(generations=gens, taper=0.8, angle_deg=(20.0, 38.0))
        r0 = _uniform(rng, spec.hv_trunk_radius_mm)
        length = _uniform(rng, spec.hv_trunk_length_mm)
        # the first few mm lie inside the IVC wall: grow without the liver check there
        stub = grow_branch(rng, root, d, 6.0, r0, TreeParams(wiggle_deg=0.0, step_mm=2.0), lambda p: True, 0)
        assert stub is not None
        tree = grow_tree(rng, stub.points[-1], d, length, r0, params, inside_liver)
        hv[label] = [stub, *tree] if tree else [stub]
    return hv, np.mean(roots, axis=0)


def _portal(spec: PhantomSpec, rng: np.random.Generator, liver: _Liver, inside_liver: Callable[..., bool]) -> list[Tube]:
    """Portal vein: main trunk from inferior-left to the hilum, then right and left trees."""
    x_c, ivc_y, ivc_z = liver.x_c, liver.ivc_y, liver.ivc_z
    hilum = np.array([x_c + rng.uniform(42.0, 58.0), ivc_y + rng.uniform(5.0, 15.0), ivc_z + rng.uniform(24.0, 32.0)])
    pr = _uniform(rng, spec.portal_trunk_radius_mm)
    main_start = hilum + np.array([45.0, 38.0, -12.0])
    main = Tube(points=np.linspace(main_start, hilum, 12), radii=np.linspace(pr, pr * 0.95, 12))
    portal = [main]
    pparams = TreeParams(generations=2, taper=0.85, angle_deg=(25.0, 45.0), length_ratio=(0.6, 0.85))
    for d, r_frac, length in (([-0.25, -1.0, 0.25], 0.82, 34.0), ([-0.15, 1.0, 0.55], 0.72, 38.0)):
        portal += grow_tree(rng, hilum, _unit(d), length, pr * r_frac, pparams, lambda p: inside_liver(p, 1.0))
    return portal


def _paint_vessels(
    spec: PhantomSpec, g: _Grid, vol: np.ndarray, hv: dict[HVLabel, list[Tube]], ivc: list[Tube], aorta: list[Tube], portal: list[Tube]
) -> None:
    """Walls first, then lumens (the IVC last, so HV roots open into it)."""
    lo, s = g.lo, g.s
    paint_tubes(vol, lo, s, portal, Tissue.PORTAL_WALL, spec.portal_wall_mm, mode="wall")
    hv_tubes = [t for tubes in hv.values() for t in tubes]
    paint_tubes(vol, lo, s, hv_tubes + ivc + aorta, Tissue.VESSEL_WALL, spec.vessel_wall_mm, mode="wall")
    paint_tubes(vol, lo, s, portal, Tissue.PORTAL, mode="lumen")
    paint_tubes(vol, lo, s, aorta, Tissue.AORTA, mode="lumen")
    for label, tubes in hv.items():
        paint_tubes(vol, lo, s, tubes, Tissue(int(label)), mode="lumen")
    paint_tubes(vol, lo, s, ivc, Tissue.IVC, mode="lumen")


def _paint_bones(
    spec: PhantomSpec, rng: np.random.Generator, g: _Grid, vol: np.ndarray, body: np.ndarray, spine_z: float, x_c: float
) -> None:
    """The spine (vertebral bodies with discs, and the posterior arch), then the ribs."""
    lo, s, xs, ys, zs = g.lo, g.s, g.xs, g.ys, g.zs
    yi = np.flatnonzero(np.abs(ys) < 18.0)
    zi = np.flatnonzero(np.abs(zs - spine_z) < 18.0)
    ysl, zsl = slice(yi[0], yi[-1] + 1), slice(zi[0], zi[-1] + 1)
    Y = ys[ysl][None, :, None]
    Z = zs[zsl][None, None, :]
    X = xs[:, None, None]
    vert = ((Y / 16.0) ** 2 + ((Z - spine_z) / 14.0) ** 2 < 1.0) & (np.mod(X + rng.uniform(0, 34), 34.0) > 6.0)
    sub = vol[:, ysl, zsl]
    sub[vert & body[:, ysl, zsl]] = Tissue.BONE
    arch = [Tube(points=np.array([[-spec.length_mm / 2, 0, spine_z - 20.0], [spec.length_mm / 2, 0, spine_z - 20.0]]), radii=np.array([6.0, 6.0]))]
    paint_tubes(vol, lo, s, arch, Tissue.BONE)
    paint_tubes(vol, lo, s, _ribs(spec, rng, x_limit=x_c + 60.0), Tissue.BONE)


def _uniform(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1]))


def _unit(v: list[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a)


def _ribs(spec: PhantomSpec, rng: np.random.Generator, x_limit: float) -> list[Tube]:
    """Ribs as oblique arcs just under the skin of the flanks, descending anteriorly."""
    n = spec.section_exponent
    a, h = spec.width_mm / 2, spec.height_mm
    depth = 11.0 + spec.rib_radius_mm
    tubes: list[Tube] = []
    for side in (-1.0, 1.0):
        x0 = -spec.length_mm / 2 + rng.uniform(8.0, 22.0)
        for _ in range(spec.ribs_per_side):
            if x0 > x_limit:
                break
            phi_top = np.deg2rad(rng.uniform(68.0, 78.0))
            phis = np.linspace(np.deg2rad(15.0), phi_top, 14)
            # superellipse points of the cross-section, then inward along the normal
            yy = a * np.cos(phis) ** (2.0 / n)
            zz = h * np.sin(phis) ** (2.0 / n)
            ty, tz = np.gradient(yy), np.gradient(zz)
            nrm = np.hypot(ty, tz)
            ny_, nz_ = -tz / nrm, ty / nrm  # inward normal (toward the centre)
            yy, zz = yy + depth * ny_, zz + depth * nz_
            travel = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(yy), np.diff(zz)))])
            xx = x0 + 0.35 * travel
            pts = np.stack([xx, side * yy, zz], axis=1)
            tubes.append(Tube(points=pts, radii=np.full(len(pts), spec.rib_radius_mm)))
            x0 += _uniform(rng, spec.rib_spacing_mm)
    return tubes
