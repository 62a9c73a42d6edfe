"""Scene → flat NumPy arrays for the tracer (no drjit here).

:func:`prepare` turns a :class:`~refnlos.scene.model.Scene` into a :class:`SceneData`: one segment
array holding the hidden geometry *and* the relay wall (last entry), a material table, the
microfacet tables of the rough materials, the SPAD / laser-spot geometry, and an optional threaded
BVH (:mod:`refnlos.transport.bvh`). Everything is validated here, before any kernel is built, so
bad input fails with a message that names the field.

Material kinds are the registry's kind ids (:mod:`refnlos.materials`), small integers the kernel
dispatches on; the feature flags ``has_<material>`` say which material code a kernel compiles.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..scene.geometry import SegmentSoup, flatten_scene
from ..materials import registry as _materials
from ..scene.model import Diffuse, Scene, material_kind
from . import bvh as _bvh
from . import microfacet as _mf
from ..runtime.memo import IdentityMemo
from .setup_cache import cached_bvh


def material_features(kinds_used, wall_kind=None, dispersion=False) -> dict:
    """The kernel feature flags of a scene: ``has_<material>`` for every registered material
    type (True when a segment, the wall included, uses it), ``has_transmissive`` (any
    refracting material), ``has_rough`` (any microfacet material), ``wall_kind`` (the wall
    material's kind id, or None) and ``has_dispersion``."""
    used = {int(k) for k in kinds_used}
    f = {t.flag: t.kind in used for t in _materials.types()}
    f["has_transmissive"] = any(t.transmissive and t.kind in used for t in _materials.types())
    f["has_rough"] = any(t.rough and t.kind in used for t in _materials.types())
    f["wall_kind"] = None if wall_kind is None else int(wall_kind)
    f["has_dispersion"] = bool(dispersion)
    return f


def general_features(features: dict) -> dict:
    """The flags of the general kernel (``specialise=False``): every material compiled; the
    wall's material and dispersion stay as the scene has them."""
    f = dict(features)
    for t in _materials.types():
        f[t.flag] = True
    f["has_transmissive"] = any(t.transmissive for t in _materials.types())
    f["has_rough"] = any(t.rough for t in _materials.types())
    return f

#: Wavelength range of dispersive renders (nm): λ is sampled uniformly in it per path.
WAVELENGTH_MIN_NM, WAVELENGTH_MAX_NM = 380.0, 780.0

#: Below this many segments (wall included) the tracer tests every segment; above, a BVH.
BRUTE_FORCE_MAX_SEGMENTS = 24


class TransportError(ValueError):
    """Scene or render parameters the engine cannot trace (named field, bad value, fix)."""


@dataclass
class SceneData:
    """Flat arrays of one scene, ready to upload (float64/int NumPy; the kernel uses float32)."""

    p0: np.ndarray            # (N, 2) segment start, wall last
    e: np.ndarray             # (N, 2) p1 - p0
    n0: np.ndarray            # (N, 2) normals at p0 (outward for closed shapes)
    n1: np.ndarray            # (N, 2) normals at p1
    mat: np.ndarray           # (N,) uint32 material index
    closed: np.ndarray        # (N,) bool, part of a closed shape with the light outside (culled)
    wall_id: int              # index of the relay-wall segment (N - 1), or -1 without wall
    kinds: np.ndarray         # (M,) uint32 material kinds
    albedo: np.ndarray        # (M,) albedo / reflectance
    ior: np.ndarray           # (M,) index of refraction (1 for non-dielectrics)
    mf_index: np.ndarray      # (M,) uint32 microfacet table index (0 if not rough)
    mf: Optional[_mf.MicrofacetTables]
    sellmeier: np.ndarray     # (M, 6) Sellmeier B1..3, C1..3 (zeros: not dispersive)
    wall_material: int        # material index of the wall
    spads: np.ndarray         # (S, 2)
    spad_normals: np.ndarray  # (S, 2)
    laser_spots: np.ndarray   # (L, 2)
    laser_origin: np.ndarray  # (2,)
    sensor_origin: np.ndarray  # (2,)
    wall_p0: np.ndarray
    wall_t: np.ndarray        # unit tangent
    wall_n: np.ndarray        # unit normal (front, facing devices)
    spad_uniform: bool        # SPADs evenly spaced along the wall (direct vicinity lookup)
    spad_u0: float            # wall coordinate of SPAD 0 (metres from wall p0)
    spad_du: float            # spacing (metres), signed
    bounds_min: np.ndarray
    bounds_max: np.ndarray
    bvh: Optional[_bvh.ThreadedBVH] = None
    features: dict = field(default_factory=dict)

    @property
    def n_segments(self) -> int:
        return len(self.p0)


def _wall_hit(origin, target, wall) -> np.ndarray:
    """Where the ray origin → target meets the relay-wall line (the laser spot x1)."""
    o = np.asarray(origin, float)
    d = np.asarray(target, float) - o
    L = np.linalg.norm(d)
    if not L > 0:
        raise TransportError("laser.target: equals laser.origin; aim the laser at the relay wall")
    d /= L
    p0 = np.asarray(wall.p0, float)
    e = np.asarray(wall.p1, float) - p0
    den = d[0] * e[1] - d[1] * e[0]
    if abs(den) < 1e-12:
        raise TransportError("laser: the ray laser.origin → laser.target is parallel to the wall")
    w = p0 - o
    t = (w[0] * e[1] - w[1] * e[0]) / den
    u = (w[0] * d[1] - w[1] * d[0]) / den
    if t <= 0 or u < -1e-9 or u > 1 + 1e-9:
        raise TransportError(
            f"laser.target: the ray from {tuple(o)} toward {tuple(target)} does not hit the relay "
            f"wall {wall.p0}–{wall.p1}; aim it at a wall point")
    return o + t * d


def _check_on_wall(points: np.ndarray, wall, what: str):
    p0 = np.asarray(wall.p0, float)
    t = np.asarray(wall.tangent, float)
    n = np.asarray(wall.normal, float)
    rel = points - p0
    off = np.abs(rel @ n)
    u = rel @ t
    if np.any(off > 1e-6) or np.any(u < -1e-9) or np.any(u > wall.length_m + 1e-9):
        i = int(np.argmax(off + np.maximum(0, -u) + np.maximum(0, u - wall.length_m)))
        raise TransportError(
            f"{what}: point {tuple(points[i])} is not on the relay wall {wall.p0}–{wall.p1}; "
            "put the points on the wall segment")


def laser_spots(scene: Scene, mode: str) -> np.ndarray:
    """The laser spots x_l of a capture mode: the hit of the laser ray (single), the SPAD points
    (confocal), ``capture.laser_points`` or the SPAD points (exhaustive)."""
    if mode == "single":
        return _wall_hit(scene.laser.origin, scene.laser.target, scene.wall)[None, :]
    if mode == "confocal":
        return np.asarray(scene.spads.positions(), float).reshape(-1, 2)
    lp = scene.capture.laser_points
    pts = scene.spads.positions() if lp is None else lp
    return np.asarray(pts, float).reshape(-1, 2)


#: Prepared scene data of the last few renders (see :func:`prepare`): the inputs it was built
#: from (segment soup first) and (mode, need_nlos, bvh) → the SceneData.
PREP_MEMO_SIZE = 4
_PREP_MEMO = IdentityMemo(PREP_MEMO_SIZE)


def _memo_inputs(scene: Scene, soup: SegmentSoup):
    """What :func:`prepare` reads from a scene besides ``mode`` and ``bvh``: the segment soup
    and the scene's (frozen) wall, bounds, SPADs, laser, sensor and laser points, or None when
    one of them is mutable (a list or an array of laser or SPAD points), which is not
    memoised."""
    lp = scene.capture.laser_points
    pts = getattr(scene.spads, "points", None)
    if (lp is not None and type(lp) is not tuple) or (pts is not None and type(pts) is not tuple):
        return None
    return (soup, scene.wall, scene.bounds, scene.spads, scene.laser, scene.sensor, lp)


def prepare(scene: Scene, mode: str, *, need_nlos: bool = True,
            bvh=None, light_points=None, soup: SegmentSoup = None) -> SceneData:
    """Validate ``scene`` and build the :class:`SceneData` of a ``mode`` capture.

    Renders of one scene object prepare it once: with the memoised ``soup`` of
    :func:`~refnlos.scene.geometry.flatten_scene` and no ``light_points``, the result is
    memoised on the identity of the soup and of the scene's frozen parts (the memo holds them,
    so their ids are not reused while it is kept), with ``mode`` and ``bvh``. Its arrays are
    then read-only, shared by those renders.

    ``light_points``: where light paths start (default: the laser spots); closed shapes that
    contain one are not back-face culled. ``bvh``: None picks brute force up to
    ``BRUTE_FORCE_MAX_SEGMENTS`` segments and a median-split BVH above; False forces brute
    force; True / ``"median"`` or ``"sah"`` force a BVH of that build
    (:func:`refnlos.transport.bvh.build`; memoised on the segments,
    :func:`refnlos.transport.setup_cache.cached_bvh`). ``soup``: ``flatten_scene(scene)`` when
    the caller has it already (it is not recomputed).
    """
    if need_nlos and scene.wall is None:
        raise TransportError("scene.wall: render() needs a relay wall (an NLOS scene); for a "
                             "scene with free emitters use render_fluence()")
    if soup is None:
        soup = flatten_scene(scene)
    inputs = _memo_inputs(scene, soup) if light_points is None and (
        bvh is None or isinstance(bvh, (bool, str))) else None
    if inputs is not None:
        hit = _PREP_MEMO.get(*inputs, extra=(mode, need_nlos, bvh))
        if hit is not None:
            return hit
    sd = _prepare(scene, mode, need_nlos, bvh, light_points, soup)
    if inputs is not None:
        for f in dataclasses.fields(sd):
            v = getattr(sd, f.name)
            if isinstance(v, np.ndarray):
                v.setflags(write=False)
        _PREP_MEMO.put(inputs, sd, extra=(mode, need_nlos, bvh))
    return sd


def _prepare(scene, mode, need_nlos, bvh, light_points, soup) -> SceneData:
    """:func:`prepare` without the memo."""
    mats = list(soup.materials)
    wall = scene.wall
    p0 = soup.p0
    e = soup.p1 - soup.p0
    n0, n1 = soup.n0, soup.n1
    mat = soup.material_index.astype(np.uint32)
    closed = soup.closed.astype(bool)
    wall_id = -1
    wall_material = 0
    if wall is not None:
        wm = wall.material
        if not _materials.of(wm).wall_ok:
            ok = " or ".join(repr(t.name) for t in _materials.types() if t.wall_ok)
            raise TransportError(
                f"wall.material: {material_kind(wm)!r} is not supported for the relay wall; use "
                f"{ok} (the estimators need a non-delta wall BSDF)")
        mats.append(wm)
        wall_material = len(mats) - 1
        wp0 = np.asarray(wall.p0, float)
        we = np.asarray(wall.p1, float) - wp0
        wn = np.asarray(wall.normal, float)
        p0 = np.concatenate([p0, wp0[None]])
        e = np.concatenate([e, we[None]])
        n0 = np.concatenate([n0, wn[None]])
        n1 = np.concatenate([n1, wn[None]])
        mat = np.concatenate([mat, np.array([wall_material], np.uint32)])
        closed = np.concatenate([closed, [False]])
        wall_id = len(p0) - 1
    if len(p0) == 0:
        if need_nlos:
            raise TransportError("scene.objects: the scene has no geometry")
        # A free-space scene: one tiny absorbing dummy segment outside the scene box keeps the
        # arrays non-empty (rays never reach it).
        far = np.asarray(scene.bounds.center, float) + 10 * np.asarray(scene.bounds.half_size)
        p0 = far[None].copy()
        e = np.array([[1e-3, 0.0]])
        n0 = n1 = np.array([[0.0, 1.0]])
        mats = [Diffuse(0.0)]
        mat = np.zeros(1, np.uint32)
        closed = np.zeros(1, bool)

    types = [_materials.of(m) for m in mats]
    kinds = np.array([t.kind for t in types], np.uint32)
    albedo = np.array([t.albedo(m) for t, m in zip(types, mats)], float)
    ior = np.array([t.ior(m) for t, m in zip(types, mats)], float)
    for i, (t, m) in enumerate(zip(types, mats)):
        if not (0.0 <= albedo[i] <= 1.0):
            raise TransportError(f"material {m!r}: albedo/reflectance {albedo[i]} must be in [0, 1]")
        if t.transmissive and not ior[i] >= 1.0:
            raise TransportError(f"material {m!r}: ior {ior[i]} must be >= 1")
        if t.rough and not m.roughness > 0:
            raise TransportError(f"material {m!r}: roughness must be > 0 (use a smooth material "
                                 "for roughness 0)")
    # Sellmeier dispersion (REFERENCE §3): n²(λ) = 1 + Σ B_i λ² / (λ² − C_i), λ in µm.
    sellmeier = np.zeros((len(mats), 6))
    lam = np.linspace(WAVELENGTH_MIN_NM, WAVELENGTH_MAX_NM, 401) * 1e-3
    for i, (t, m) in enumerate(zip(types, mats)):
        coef = None if t.sellmeier is None else t.sellmeier(m)
        if coef is not None:
            Bc, Cc = tuple(coef[:3]), tuple(coef[3:])
            if len(Bc) != 3 or len(Cc) != 3:
                raise TransportError(f"material {m!r}: sellmeier_b and sellmeier_c need three "
                                     "coefficients each (λ in µm)")
            n2 = 1.0 + sum(b * lam ** 2 / (lam ** 2 - c) for b, c in zip(Bc, Cc))
            if not np.all(np.isfinite(n2)) or np.any(n2 < 1.0):
                raise TransportError(
                    f"material {m!r}: the Sellmeier n²(λ) is not >= 1 over "
                    f"[{WAVELENGTH_MIN_NM:.0f}, {WAVELENGTH_MAX_NM:.0f}] nm (a pole C_i = λ² in "
                    "range?); check sellmeier_c (µm²)")
            sellmeier[i] = Bc + Cc
    rough = sorted({float(m.roughness) for t, m in zip(types, mats) if t.rough})
    mf_tables = _mf.build_tables(rough) if rough else None
    mf_index = np.array([rough.index(float(m.roughness)) if t.rough else 0
                         for t, m in zip(types, mats)], np.uint32)

    b = scene.bounds
    bmin = np.asarray(b.center, float) - np.asarray(b.half_size, float)
    bmax = np.asarray(b.center, float) + np.asarray(b.half_size, float)
    if not np.all(bmax > bmin):
        raise TransportError(f"bounds.half_size: {b.half_size} must be positive")

    features = material_features(np.unique(kinds[mat]),
                                 kinds[wall_material] if wall is not None else None,
                                 bool(np.any(sellmeier[mat, :3].sum(1) > 0)))

    # bvh: None (automatic by size), False (brute force), True / "sah" / "median" (build).
    if bvh is not None and not isinstance(bvh, bool) and bvh not in ("sah", "median"):
        raise TransportError(f"bvh: {bvh!r} must be None, True, False, 'sah' or 'median'")
    use_bvh = (len(p0) > BRUTE_FORCE_MAX_SEGMENTS) if bvh is None else bvh is not False
    # Median split by default: it renders as fast as the SAH tree (the same per-vertex packet
    # cost, see bvh.py) and builds in 8 instead of 37 ms for the Bunny, at every render.
    method = bvh if isinstance(bvh, str) else "median"
    tree = None
    if use_bvh:
        if wall_id >= 0 and len(p0) > 1:
            # The relay wall (one long segment, its box spans the scene) stays out of the
            # tree; the kernel tests it on its own before the traversal. ``order`` still
            # covers every segment, the wall last.
            hidden = np.arange(len(p0)) != wall_id
            tree = cached_bvh(p0[hidden], p0[hidden] + e[hidden], method)
            tree = dataclasses.replace(
                tree, order=np.concatenate([np.nonzero(hidden)[0][tree.order], [wall_id]]),
                separate_wall=True)
        else:
            tree = cached_bvh(p0, p0 + e, method)

    if wall is not None:
        spads = np.asarray(scene.spads.positions(), float).reshape(-1, 2)
        if len(spads) == 0:
            raise TransportError("spads: the SPAD array is empty; give spads.count >= 1")
        _check_on_wall(spads, wall, "spads")
        spots = laser_spots(scene, mode)
        if mode != "single":
            _check_on_wall(spots, wall, "capture.laser_points" if mode == "exhaustive" else "spads")
        wall_p0 = np.asarray(wall.p0, float)
        wall_t = np.asarray(wall.tangent, float)
        wall_n = np.asarray(wall.normal, float)
        u = (spads - wall_p0) @ wall_t
        du = float(u[1] - u[0]) if len(u) > 1 else 1.0
        uniform = len(u) == 1 or (abs(du) > 0 and np.allclose(np.diff(u), du, rtol=0, atol=1e-9))
        laser_origin = np.asarray(scene.laser.origin, float)
        sensor_origin = np.asarray(scene.sensor.origin, float)
        for what, pt in (("laser.origin", laser_origin), ("sensor.origin", sensor_origin)):
            if (pt - wall_p0) @ wall_n <= 0:
                raise TransportError(f"{what}: {tuple(pt)} is behind the relay wall; place the "
                                     "device on the side the wall normal points to")
        spad_u0 = float(u[0])
    else:
        spads = np.zeros((0, 2))
        spots = np.zeros((0, 2))
        wall_p0 = wall_t = wall_n = np.zeros(2)
        uniform, spad_u0, du = False, 0.0, 1.0
        laser_origin = sensor_origin = np.zeros(2)

    # Closed shapes that contain a light start (a room built as a Polygon) are not culled.
    if len(soup) and np.any(soup.closed):
        from matplotlib.path import Path

        starts = spots if light_points is None else np.asarray(light_points, float).reshape(-1, 2)
        for si in np.unique(soup.shape_index[soup.closed]):
            sel = np.nonzero(soup.shape_index == si)[0]
            if len(starts) and np.any(Path(soup.p0[sel]).contains_points(starts)):
                closed[sel] = False

    return SceneData(
        p0=p0, e=e, n0=n0, n1=n1, mat=mat, closed=closed, wall_id=wall_id, kinds=kinds, albedo=albedo, ior=ior,
        mf_index=mf_index, mf=mf_tables, sellmeier=sellmeier, wall_material=wall_material, spads=spads,
        spad_normals=np.tile(wall_n, (len(spads), 1)), laser_spots=spots,
        laser_origin=laser_origin, sensor_origin=sensor_origin, wall_p0=wall_p0, wall_t=wall_t,
        wall_n=wall_n, spad_uniform=bool(uniform), spad_u0=spad_u0, spad_du=du,
        bounds_min=bmin, bounds_max=bmax, bvh=tree, features=features)
