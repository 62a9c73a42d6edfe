"""The z-invariant 3D Mitsuba/mitransient scene of a 2D refnlos scene (REFERENCE §7).

Every hidden segment becomes a rectangle extruded along z over ``[-half_height_m, half_height_m]``
(two-sided Lambertian, 3D BRDF ρ/π; a refnlos ``Mirror`` becomes a two-sided perfect specular
``conductor`` with ``material = none`` scaled by its reflectance), the relay wall becomes rectangles with the wall's Lambertian
albedo, the laser spot becomes a thin Lambertian emitter strip along z on the wall, and the SPADs
are the pixel centres (z = 0) of a sensor attached to the wall. Rendered with mitransient's
``transient_path`` (``transient_nlos_path`` over-counts area emitters, REFERENCE §7), CPU variant
``llvm_ad_mono``. Mitsuba is imported lazily (only when a function here is called).

Why steady state matches flatland in absolute value
----------------------------------------------------
For a z-invariant Lambertian configuration, a receiver at 2D distance r from a z-invariant
Lambertian source line of radiance L₃ sees, integrating the source over z (R² = r² + z²,
cos_3D = r cos_2D / R at both ends)::

    E₃ = ∫ L₃ cos cos / R² dA = L₃ cos θ₁ cos θ₂ r² ∫ dz / (r² + z²)² · dl = (π/2) L₃ · cos θ₁ cos θ₂ / r · dl.

In flatland E₂ = L₂ cos θ₁ cos θ₂ / r dl. So if every 3D radiance is L₃ = (2/π) L₂, every 3D
irradiance equals the 2D one, E₃ = E₂; and a Lambertian reflection keeps the relation:
L₃ = (ρ/π) E₃ = (2/π)(ρ/2) E₂ = (2/π) L₂. By induction over the bounces, the radiance leaving the
relay wall at a SPAD point in 3D is (2/π) times the flatland H. **render_extruded returns
(π/2) × the mitransient measurement**, which is then directly comparable with the 2D H.

A planar mirror extruded along z has its normal in the (x, y) plane, so it keeps the z component
of a ray: a chain Lambertian → mirror → Lambertian is, unfolded, one straight z-invariant leg of
the unfolded 2D length r₁ + r₂, and the same z integral gives (π/2) L₃ cos cos / (r₁ + r₂) —
the flatland mirror transport. The (π/2) rule holds for scenes with mirrors too.

Emitter strip normalisation (derivation)
----------------------------------------
The 2D laser puts unit power on x_l; the wall re-emits ρ_w with intensity I(θ) = (ρ_w/2) cos θ
(W/rad), i.e. the irradiance it produces at a point y is E₂(y) = (ρ_w/2) cos θ_l cos θ_y / r.
The 3D strip is a Lambertian area emitter of width w (across z, along the wall) and radiance L_e,
infinitely long in z. By the z-integral above, E₃(y) = (π/2) L_e w cos θ_l cos θ_y / r. Setting
E₃ = E₂ gives

    L_e = ρ_w / (π w),

i.e. the strip emits π L_e w = ρ_w watt per metre of z, exactly the power the 2D laser spot
re-emits, and (as a 2D source of width w its radiance would be L₂ = ρ_w/(2w)) L_e = (2/π) L₂ —
consistent with the rule above. The strip sits ``strip_offset_m`` in front of the wall (so it
does not z-fight with it) with a black BSDF; SPADs must not lie under it.

Sensor and time
---------------
The SPADs are the centres of the pixels of a ``width = n_spads, height = 1`` film on a wall
rectangle spanning the SPAD cells exactly (so SPADs must be equally spaced along the wall). The
sensor is a small subclass of mitransient's ``nlos_capture_meter`` whose ray for each pixel starts
``sensor_offset_m`` in front of its SPAD point (so no hidden geometry can block the sensing ray —
refnlos's H has no visibility to x_s0) and a subclass of ``transient_path`` adds a per-pixel time
offset to every recorded path: ``t0_s − sensor_offset_m`` with t0_s = |x0 − x_l| + |x_s − x_s0|
if ``first_and_last`` else 0 (``transient_path`` has no ``account_first_and_last_bounces``; the
strip emitter has no laser leg). Bins hold the integral over the bin (mitransient's transient film
accumulates sample_value / spp), like refnlos.

The transient 3D response is *not* the 2D one (each segment's delay is smeared by the
z-offsets, REFERENCE §7); only the steady state is compared in absolute value. Finite height
(±Z) truncates the z-integrals: the relative bias is ≈ (4/3π)(r/Z)³ per leg (≈ 1e-3 for
r = 1.3 m, Z = 10 m). :func:`third_bounce_steady_finite_height` corrects it for diffuse scenes;
:func:`steady_with_mirrors` computes the steady state of one diffuse bounce with at most one
mirror reflection on each leg (image method, unfolded lengths), infinite or finite height.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

from refnlos.scene.geometry import flatten_scene
from refnlos.scene.model import Diffuse, Mirror, Scene

from . import analytic

__all__ = [
    "ExtrudedScene",
    "build_extruded",
    "render_extruded",
    "render_extruded_raw",
    "steady_state_2d_equivalent",
    "RADIANCE_3D_TO_2D",
    "finite_height_factor",
    "third_bounce_steady_finite_height",
    "extruded_segments",
    "steady_with_mirrors",
]

#: 2D H = RADIANCE_3D_TO_2D × (3D radiance leaving the wall), for a z-invariant scene.
RADIANCE_3D_TO_2D = math.pi / 2.0

_MI = None


def _mitsuba():
    """Import mitsuba (llvm_ad_mono) and mitransient, and register refnlos's two plugins."""
    global _MI
    if _MI is not None:
        return _MI
    from refnlos.runtime.backend import configure_llvm

    configure_llvm()
    import mitsuba as mi

    if mi.variant() != "llvm_ad_mono":
        mi.set_variant("llvm_ad_mono")
    import drjit as dr
    import mitransient  # noqa: F401  (registers transient plugins)
    from mitransient.integrators.transientpath import TransientPath
    from mitransient.sensors.nloscapturemeter import NLOSCaptureMeter

    class WallPointMeter(NLOSCaptureMeter):
        """nlos_capture_meter whose ray for a pixel starts ``offset_m`` in front of the pixel's
        wall point (along ``normal_{x,y,z}``) instead of at a common sensor origin."""

        def __init__(self, props):
            super().__init__(props)
            self.offset_m = props.get("offset_m", 1e-3)
            self.normal = mi.ScalarVector3f(props.get("normal_x", 0.0),
                                            props.get("normal_y", 0.0),
                                            props.get("normal_z", 0.0))

        def _ray(self, time, sample2, active):
            grid_sample = self._pixel_to_sample(dr.floor(sample2 * self.film_size) + 0.5)
            target = self.get_shape().sample_position(time, grid_sample, active).p
            origin = target + self.offset_m * mi.Vector3f(self.normal)
            d = mi.Vector3f(-self.normal[0], -self.normal[1], -self.normal[2])
            return mi.RayDifferential3f(origin, d, time, []), mi.Spectrum(1.0)

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            return self._ray(time, sample2, active)

        def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
            return self._ray(time, sample2, active)

    class OffsetTransientPath(TransientPath):
        """transient_path that adds a per-pixel (film x) OPL offset to every recorded path.

        ``pixel_offsets_m`` is a comma-separated list, one value per film column."""

        def __init__(self, props):
            super().__init__(props)
            text = props.get("pixel_offsets_m", "")
            vals = [float(v) for v in text.split(",")] if text else [0.0]
            self.pixel_offsets = mi.Float(vals)
            self.n_offsets = len(vals)

        def add_transient_f(self, film, pos, ray_weight, sample_scale):
            ix = dr.clip(mi.UInt32(dr.floor(pos.x)), 0, self.n_offsets - 1)
            off = dr.gather(mi.Float, self.pixel_offsets, ix)
            return (lambda spec, distance, wavelengths, active, laser_x=None, laser_y=None:
                    film.add_transient_data(pos, distance + off, wavelengths, spec * sample_scale,
                                            ray_weight, active, laser_x=laser_x,
                                            laser_y=laser_y))

    mi.register_sensor("refnlos_wall_point_meter", lambda props: WallPointMeter(props))
    mi.register_integrator("refnlos_transient_path", lambda props: OffsetTransientPath(props))
    _MI = mi
    return mi


# --------------------------------------------------------------------------------------------
# The finite-height (±Z) correction of the third bounce, NumPy only
# --------------------------------------------------------------------------------------------


def _G(x, r):
    """Antiderivative of 1 / (r² + x²)²."""
    return x / (2 * r * r * (r * r + x * x)) + np.arctan(x / r) / (2 * r ** 3)


def finite_height_factor(r1, r2, half_height_m: float, n_nodes: int = 96) -> np.ndarray:
    """κ(r1, r2) = (3D third bounce with all surfaces of height ±Z) / (infinitely tall).

    For a hidden point at 2D distances r1 from the laser spot and r2 from the SPAD (sensor at
    z = 0, strip and hidden surface over z ∈ [−Z, Z]), the 3D kernel is
    ∫∫ dz_e dz_y r1² r2² / ((r1² + (z_e − z_y)²)² (r2² + z_y²)²), which is (π/2r1³)(π/2r2³) when
    Z → ∞. The z_e integral is closed form; z_y = r2 tan φ is integrated by Gauss–Legendre.
    Visibility of extruded geometry is z-invariant, so H_3D(Z) = ∫ H_2D-integrand · κ dl exactly.
    """
    r1 = np.asarray(r1, float)
    r2 = np.asarray(r2, float)
    Z = float(half_height_m)
    x, w = np.polynomial.legendre.leggauss(n_nodes)
    phi_max = np.arctan(Z / r2)
    phi = phi_max[..., None] * x
    zy = r2[..., None] * np.tan(phi)
    r1e = r1[..., None]
    F1 = _G(Z - zy, r1e) - _G(-Z - zy, r1e)
    integral = (F1 * np.cos(phi) ** 2 * w).sum(axis=-1) * phi_max
    return (2.0 / np.pi) * (2.0 * r1 ** 3 / np.pi) * integral


def third_bounce_steady_finite_height(scene: Scene, half_height_m: float, laser_spot=None,
                                      spads=None) -> np.ndarray:
    """The steady third bounce the extruded scene of height ±Z should produce (2D units):
    :func:`validation.analytic.third_bounce_steady` with the integrand weighted by
    :func:`finite_height_factor`. Neglects the strip width (O(w²)) and the strip offset."""
    st = analytic._setup(scene, spads, None, None, None, None)
    x_l = analytic._resolve_laser(scene, laser_spot)
    return analytic._third_bounce_one_laser(
        st, x_l, False, 0.3, 8, weight=lambda rp, rq: finite_height_factor(rp, rq,
                                                                           half_height_m))


# --------------------------------------------------------------------------------------------
# Hidden geometry with mirrors, and the image-method steady state (NumPy only)
# --------------------------------------------------------------------------------------------


@dataclass
class ExtrudableSegments:
    """Straight hidden segments for the extruded scene: end points (N, 2), a unit normal (N, 2)
    (two-sided), ``mirror`` (N,) bool and ``value`` (N,): the Lambertian albedo, or the mirror
    reflectance."""

    p0: np.ndarray
    p1: np.ndarray
    normal: np.ndarray
    mirror: np.ndarray
    value: np.ndarray

    def __len__(self) -> int:
        return len(self.p0)


def extruded_segments(scene: Scene) -> ExtrudableSegments:
    """The hidden geometry as straight Diffuse or Mirror segments (``ValueError`` naming the
    object otherwise: curved shapes, dielectrics and rough materials are not extruded here)."""
    from refnlos.scene.model import Box, Polygon, Polyline, Segment

    for k, obj in enumerate(scene.objects):
        if not isinstance(obj, (Segment, Polyline, Polygon, Box)):
            raise ValueError(
                f"scene.objects[{k}]: {type(obj).__name__} is not supported by the extruded "
                "Mitsuba scene (only Segment, Polyline, Polygon, Box); tessellate it")
        if not isinstance(obj.material, (Diffuse, Mirror)):
            raise ValueError(
                f"scene.objects[{k}].material: {type(obj.material).__name__} is not supported by "
                "the extruded Mitsuba scene (only Diffuse and Mirror)")
    soup = flatten_scene(scene)
    mats = [soup.materials[m] for m in soup.material_index]
    mirror = np.array([isinstance(m, Mirror) for m in mats], dtype=bool)
    value = np.array([m.reflectance if isinstance(m, Mirror) else m.albedo for m in mats],
                     dtype=np.float64)
    d = soup.p1 - soup.p0
    L = np.linalg.norm(d, axis=1)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.where(L > 0, L, 1.0)[:, None]
    return ExtrudableSegments(soup.p0.astype(np.float64), soup.p1.astype(np.float64), normal,
                              mirror, value)


def _blocked(p, Y, segs: ExtrudableSegments, skip):
    """(len(Y),) bool: the open segments p–Y[k] cross a segment other than those in ``skip``
    (closed end intervals)."""
    out = np.zeros(len(Y), bool)
    D = Y - p
    for k in range(len(segs)):
        if k in skip:
            continue
        q0, e = segs.p0[k], segs.p1[k] - segs.p0[k]
        den = D[:, 0] * e[1] - D[:, 1] * e[0]
        w = q0 - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[0] * e[1] - w[1] * e[0]) / den
            u = (w[0] * D[:, 1] - w[1] * D[:, 0]) / den
        out |= (den != 0) & (t > 1e-12) & (t < 1 - 1e-12) & (u >= 0) & (u <= 1)
    return out


def _legs(p, Y, i, segs: ExtrudableSegments, n_w):
    """The ways light travels between the wall point ``p`` and the points Y of diffuse segment i
    with no or one mirror reflection: a list of (weight (len(Y),), unfolded length (len(Y),),
    side (len(Y),) sign of the arrival at Y w.r.t. segment i's normal, number of mirrors), weight =
    cos at p (wall normal) · |cos| at Y · reflectance, 0 where invalid or occluded."""
    n_i = segs.normal[i]
    out = []
    # direct
    v = p - Y
    r = np.linalg.norm(v, axis=1)
    cos_p = -(v @ n_w) / r
    side = np.sign(v @ n_i)
    ok = (cos_p > 0) & ~_blocked(p, Y, segs, {i})
    out.append((np.where(ok, cos_p * np.abs(v @ n_i) / r, 0.0), r, side, 0))
    for m in np.nonzero(segs.mirror)[0]:
        q0, q1, nm = segs.p0[m], segs.p1[m], segs.normal[m]
        hp = float((p - q0) @ nm)
        hy = (Y - q0) @ nm
        pi = p - 2 * hp * nm                          # image of p in the mirror's line
        same = (hy * hp > 0)
        lam = np.where(same, hy / np.where(same, hy - (pi - q0) @ nm, 1.0), 0.0)
        Q = Y + lam[:, None] * (pi - Y)               # where Y → image crosses the mirror line
        e = q1 - q0
        uq = ((Q - q0) @ e) / (e @ e)
        ok = same & (uq >= 0) & (uq <= 1)
        v = Q - Y                                     # from Y toward the mirror point
        rv = np.linalg.norm(v, axis=1)
        vq = Q - p
        rq = np.linalg.norm(vq, axis=1)
        cos_p = (vq @ n_w) / np.where(rq > 0, rq, 1.0)
        ok &= cos_p > 0
        ok &= ~_blocked(p, Q, segs, {i, m})          # leg p → Q
        # leg Q → Y (per node, its own start point): vectorised over nodes by segment tests
        D = Y - Q
        blk = np.zeros(len(Y), bool)
        for k in range(len(segs)):
            if k in (i, m):
                continue
            c0, ce = segs.p0[k], segs.p1[k] - segs.p0[k]
            den = D[:, 0] * ce[1] - D[:, 1] * ce[0]
            w = c0 - Q
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (w[:, 0] * ce[1] - w[:, 1] * ce[0]) / den
                u = (w[:, 0] * D[:, 1] - w[:, 1] * D[:, 0]) / den
            blk |= (den != 0) & (t > 1e-12) & (t < 1 - 1e-12) & (u >= 0) & (u <= 1)
        ok &= ~blk
        R = rv + rq
        wgt = np.where(ok, segs.value[m] * cos_p * np.abs(v @ n_i) / np.where(rv > 0, rv, 1.0),
                       0.0)
        out.append((wgt, R, np.sign(v @ n_i), 1))
    return out


def steady_with_mirrors(scene: Scene, half_height_m: Optional[float] = None, laser_spot=None,
                        spads=None, *, bounce_max: int = 4, n_nodes: int = 20000) -> np.ndarray:
    """Steady state H (2D units, all times) of paths x_l → [mirror] → y → [mirror] → x_s with one
    Lambertian vertex y and at most one mirror reflection on each leg, bounce ≤ ``bounce_max``
    (3 + number of mirrors), by the image method and a midpoint rule of ``n_nodes`` nodes per
    diffuse segment with exact per-node visibility (float64). Each leg has the unfolded length R
    and the flatland kernel cos · cos / R; with ``half_height_m`` the integrand is weighted by
    :func:`finite_height_factor` (R_l, R_s) (the extruded scene of height ±Z: an unfolded mirror
    leg is one straight z-invariant leg). Accuracy: the midpoint rule, O(1/n_nodes) at
    visibility edges. Paths with two Lambertian hidden vertices are not included.
    """
    segs = extruded_segments(scene)
    rho_w = analytic._wall_albedo(scene)
    n_w = np.asarray(scene.wall.normal, float)
    x_l = analytic._resolve_laser(scene, laser_spot)
    spads = np.asarray(scene.spads.positions() if spads is None else spads,
                       np.float64).reshape(-1, 2)
    analytic._check_on_wall(scene, spads, "spads")
    H = np.zeros(len(spads))
    u = (np.arange(n_nodes) + 0.5) / n_nodes
    for i in np.nonzero(~segs.mirror)[0]:
        a, b = segs.p0[i], segs.p1[i]
        L = float(np.linalg.norm(b - a))
        Y = a + u[:, None] * (b - a)
        legs_l = _legs(x_l, Y, i, segs, n_w)
        K = (rho_w / 2) * (segs.value[i] / 2) * (rho_w / 2) * L / n_nodes
        for s, x_s in enumerate(spads):
            for wl, Rl, sl, ml in legs_l:
                for ws, Rs, ss, ms in _legs(x_s, Y, i, segs, n_w):
                    if 3 + ml + ms > bounce_max:
                        continue
                    f = wl * ws / (Rl * Rs) * (sl * ss > 0)
                    if half_height_m is not None:
                        nz = f > 0
                        if np.any(nz):
                            f = f.copy()
                            f[nz] *= finite_height_factor(Rl[nz], Rs[nz], half_height_m)
                    H[s] += K * f.sum()
    return H


# --------------------------------------------------------------------------------------------
# Scene construction (pure NumPy / dicts; the dict is turned into a Mitsuba scene at render)
# --------------------------------------------------------------------------------------------


def _rect_to_world(p0, p1, half_height_m, normal2d):
    """4×4 matrix mapping Mitsuba's rectangle [-1,1]² (normal +z) onto the extrusion of the 2D
    segment p0–p1 over z ∈ [−h, h], with its normal = ``normal2d`` and local x along p0→p1 (so a
    film's pixel columns run from p0 to p1)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    c = 0.5 * (p0 + p1)
    c0 = np.array([0.5 * (p1 - p0)[0], 0.5 * (p1 - p0)[1], 0.0])
    c2 = np.array([normal2d[0], normal2d[1], 0.0])
    c1 = np.array([0.0, 0.0, -half_height_m])
    if np.dot(c0, np.cross(c1, c2)) < 0:
        c1 = -c1
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = c0, c1, c2, [c[0], c[1], 0.0]
    return M


@dataclass
class ExtrudedScene:
    """A built extruded scene: the Mitsuba scene dict (without integrator), the integrator dict,
    and the 2D quantities used to build it."""

    scene_dict: dict
    integrator_dict: dict
    spads: np.ndarray
    laser_spot: np.ndarray
    offsets_m: np.ndarray
    strip_radiance: float
    strip_width_m: float
    half_height_m: float


def _spad_span(scene: Scene, spads: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Start/end of the wall interval whose n equal cells have the SPADs at their centres."""
    n = len(spads)
    if n == 1:
        t = np.asarray(scene.wall.tangent)
        h = 1e-3
        return spads[0] - h * t, spads[0] + h * t
    step = (spads[-1] - spads[0]) / (n - 1)
    dev = np.abs(spads - (spads[0] + np.arange(n)[:, None] * step)).max()
    if dev > 1e-9 * (1 + np.abs(spads).max()):
        raise ValueError("spads: the extruded Mitsuba scene needs equally spaced SPAD points on "
                         f"the wall (deviation {dev:.3g} m); render unevenly spaced SPADs "
                         "separately")
    return spads[0] - 0.5 * step, spads[-1] + 0.5 * step


def build_extruded(scene: Scene, laser_spot=None, spads=None, delta_t_m=None, n_bins=None,
                   t_start_m=None, first_and_last=None, *, half_height_m: float = 10.0,
                   strip_width_m: float = 1e-3, strip_offset_m: float = 1e-4,
                   sensor_offset_m: float = 1e-3, max_depth: int = 3,
                   spp: int = 1024) -> ExtrudedScene:
    """Build the z-invariant 3D scene dict of a 2D scene of straight diffuse or mirror geometry.

    Parameters
    ----------
    scene : refnlos Scene (Diffuse or Mirror Segment/Polyline/Polygon/Box objects, Diffuse
        wall).
    laser_spot : (2,) laser spot on the wall; default the laser ray / wall intersection.
    spads : (n, 2) equally spaced SPAD points on the wall; default ``scene.spads.positions()``.
    delta_t_m, n_bins, t_start_m, first_and_last : time bins (OPL metres), defaults from
        ``scene.capture``.
    half_height_m : extrusion half-height Z (m).
    strip_width_m, strip_offset_m : emitter strip width w and its distance in front of the wall.
    sensor_offset_m : distance in front of each SPAD point where its sensing ray starts.
    max_depth : Mitsuba path depth; 3 = third bounce only (sensor → x_s → y → strip), 4 adds the
        fourth bounce (refnlos bounce 4, e.g. x_l → mirror → y → x_s), -1 all.
    spp : samples per SPAD for the sampler in the dict (``render`` may override it).
    """
    hid = extruded_segments(scene)  # validates shapes and materials
    rho_w = analytic._wall_albedo(scene)
    cap = scene.capture
    spads = np.asarray(scene.spads.positions() if spads is None else spads,
                       np.float64).reshape(-1, 2)
    analytic._check_on_wall(scene, spads, "spads")
    x_l = analytic._resolve_laser(scene, laser_spot)
    delta_t_m = float(cap.delta_t_m if delta_t_m is None else delta_t_m)
    n_bins = int(cap.n_bins if n_bins is None else n_bins)
    t_start_m = float(cap.t_start_m if t_start_m is None else t_start_m)
    first_and_last = bool(cap.first_and_last if first_and_last is None else first_and_last)
    if not (half_height_m > 0):
        raise ValueError(f"half_height_m: {half_height_m!r} must be positive")
    wall = scene.wall
    t = np.asarray(wall.tangent)
    n_w = np.asarray(wall.normal)
    w0 = np.asarray(wall.p0, float)
    L = wall.length_m
    if np.min(np.abs((spads - x_l) @ t)) <= 0.5 * strip_width_m:
        raise ValueError(f"spads: a SPAD lies under the {strip_width_m} m emitter strip at the "
                         "laser spot; the extruded scene cannot sense there (no confocal)")

    lo, hi = _spad_span(scene, spads)
    s_lo, s_hi = float((lo - w0) @ t), float((hi - w0) @ t)
    if min(s_lo, s_hi) < -1e-9 or max(s_lo, s_hi) > L + 1e-9:
        raise ValueError("spads: the SPAD cells extend beyond the relay wall")

    def diffuse(rho, two_sided=False):
        b = {"type": "diffuse", "reflectance": {"type": "uniform", "value": float(rho)}}
        return {"type": "twosided", "material": b} if two_sided else b

    def mirror(refl):
        # material "none": a perfect conductor (reflectance 1), scaled by the reflectance
        b = {"type": "conductor", "material": "none",
             "specular_reflectance": {"type": "uniform", "value": float(refl)}}
        return {"type": "twosided", "material": b}

    d = {"type": "scene"}
    # hidden segments: two-sided Lambertian or mirror rectangles
    for k in range(len(hid)):
        d[f"hidden_{k}"] = {"type": "rectangle",
                            "to_world": ("rect", hid.p0[k], hid.p1[k], hid.normal[k]),
                            "bsdf": (mirror(hid.value[k]) if hid.mirror[k]
                                     else diffuse(hid.value[k], two_sided=True))}
    # relay wall: the SPAD span (with the sensor) and the rest
    a, b = sorted((s_lo, s_hi))
    if a > 1e-9:
        d["wall_a"] = {"type": "rectangle", "to_world": ("rect", w0, w0 + a * t, n_w),
                       "bsdf": diffuse(rho_w)}
    if b < L - 1e-9:
        d["wall_b"] = {"type": "rectangle", "to_world": ("rect", w0 + b * t, w0 + L * t, n_w),
                       "bsdf": diffuse(rho_w)}
    x0, xs0 = np.asarray(scene.laser.origin, float), np.asarray(scene.sensor.origin, float)
    if first_and_last:
        t0 = np.linalg.norm(x0 - x_l) + np.linalg.norm(spads - xs0, axis=1)
    else:
        t0 = np.zeros(len(spads))
    offsets = t0 - sensor_offset_m
    film = {"type": "transient_hdr_film", "width": len(spads), "height": 1,
            "temporal_bins": n_bins, "bin_width_opl": delta_t_m, "start_opl": t_start_m,
            "rfilter": {"type": "box"}}
    d["wall_spads"] = {
        "type": "rectangle", "to_world": ("rect", lo, hi, n_w), "bsdf": diffuse(rho_w),
        "sensor": {"type": "refnlos_wall_point_meter", "offset_m": float(sensor_offset_m),
                   "normal_x": float(n_w[0]), "normal_y": float(n_w[1]), "normal_z": 0.0,
                   "film": film, "sampler": {"type": "independent", "sample_count": int(spp)}}}
    # emitter strip: L_e = ρ_w / (π w), black, just in front of the wall
    Le = rho_w / (math.pi * strip_width_m)
    c = x_l + strip_offset_m * n_w
    d["laser_strip"] = {"type": "rectangle",
                        "to_world": ("rect", c - 0.5 * strip_width_m * t,
                                     c + 0.5 * strip_width_m * t, n_w),
                        "bsdf": diffuse(0.0),
                        "emitter": {"type": "area",
                                    "radiance": {"type": "uniform", "value": Le}}}
    integ = {"type": "refnlos_transient_path", "max_depth": int(max_depth),
             "rr_depth": 1000, "pixel_offsets_m": ",".join(repr(float(v)) for v in offsets)}
    return ExtrudedScene(d, integ, spads, x_l, offsets, Le, strip_width_m, half_height_m)


def _materialise(obj, half_height_m):
    """Replace the ("rect", p0, p1, n) placeholders by Mitsuba transforms."""
    import mitsuba as mi

    if isinstance(obj, dict):
        return {k: _materialise(v, half_height_m) for k, v in obj.items()}
    if isinstance(obj, tuple) and obj and obj[0] == "rect":
        return mi.ScalarTransform4f(_rect_to_world(obj[1], obj[2], half_height_m,
                                                   obj[3]).tolist())
    return obj


def render_extruded_raw(ext: ExtrudedScene, spp: int, seed: int = 0,
                        lanes_per_pass: int = 1 << 22) -> Tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]:
    """Render an :class:`ExtrudedScene` in passes of ≤ ``lanes_per_pass`` rays.

    Returns (steady (n_spads,), transient (n_spads, n_bins), per-pass steady (n_pass, n_spads))
    as mitransient measures them (3D radiance leaving the wall, bins = bin integrals), each
    pass with its own seed, weighted by its sample count. Per-pass values give the MC error.
    """
    mi = _mitsuba()
    scene = mi.load_dict(_materialise(ext.scene_dict, ext.half_height_m))
    integrator = mi.load_dict(ext.integrator_dict)
    n = len(ext.spads)
    per_pass = max(1, min(int(spp), lanes_per_pass // n))
    counts = [per_pass] * (int(spp) // per_pass)
    if int(spp) % per_pass:
        counts.append(int(spp) % per_pass)
    steady_sum, trans_sum, passes = 0.0, 0.0, []
    for k, c in enumerate(counts):
        st, tr = integrator.render(scene, sensor=0, seed=int(seed) * 100_003 + k, spp=c)
        st = np.asarray(st, dtype=np.float64).reshape(n)
        tr = np.asarray(tr, dtype=np.float64)[0, :, :, 0]
        steady_sum = steady_sum + c * st
        trans_sum = trans_sum + c * tr
        passes.append(st)
    total = float(sum(counts))
    return steady_sum / total, trans_sum / total, np.array(passes)


def render_extruded(scene: Scene, spp: int = 1 << 16, delta_t_m=None, n_bins=None, seed: int = 0,
                    *, laser_spot=None, spads=None, t_start_m=None, first_and_last=None,
                    return_steady: bool = False, **build_kw):
    """Transient H[s, n] of the extruded 3D scene in refnlos normalisation, (n_spads, n_bins).

    (π/2) × mitransient's measurement (see the module docstring): with that factor its time
    integral equals the 2D steady state H exactly for a z-invariant scene; the time profile is
    the 3D one (z-smeared delays). ``spp`` samples per SPAD; ``build_kw`` go to
    :func:`build_extruded` (``half_height_m``, ``strip_width_m``, ``max_depth``, ...).
    With ``return_steady`` also returns the steady state (n_spads,) from mitransient's steady
    film (all times, not just the window).
    """
    ext = build_extruded(scene, laser_spot, spads, delta_t_m, n_bins, t_start_m, first_and_last,
                         spp=spp, **build_kw)
    steady, trans, _ = render_extruded_raw(ext, spp, seed)
    if return_steady:
        return RADIANCE_3D_TO_2D * trans, RADIANCE_3D_TO_2D * steady
    return RADIANCE_3D_TO_2D * trans


def steady_state_2d_equivalent(scene: Scene, spp: int = 1 << 20, seeds: Sequence[int] = (0, 1),
                               *, laser_spot=None, spads=None, return_passes: bool = False,
                               **build_kw):
    """Time-integrated extruded-scene H per SPAD in 2D units, and its Monte Carlo standard error.

    Renders ``spp`` samples per SPAD for each seed (in passes); the standard error is the spread
    of all independent passes over all seeds (≥ 2 passes needed). Returns (mean, stderr), both
    (n_spads,), already multiplied by π/2 so ``mean`` is comparable with
    :func:`validation.analytic.third_bounce_steady` in absolute value. With ``return_passes``
    also the number of independent passes (the SE has that many minus one degrees of freedom).
    """
    ext = build_extruded(scene, laser_spot, spads, n_bins=1, spp=spp, **build_kw)
    n = len(ext.spads)
    n_pass = max(4, math.ceil(spp * n / (1 << 22)))  # >= 4 equal passes of <= 4M rays
    per_pass = max(1, spp // n_pass)
    passes = []
    for s in seeds:
        _, _, p = render_extruded_raw(ext, per_pass * n_pass, s, lanes_per_pass=per_pass * n)
        passes.append(p)
    P = np.concatenate(passes)
    if len(P) < 2:
        raise ValueError("steady_state_2d_equivalent: needs at least 2 independent passes; give "
                         "2+ seeds")
    mean = P.mean(axis=0)
    se = P.std(axis=0, ddof=1) / math.sqrt(len(P))
    if return_passes:
        return RADIANCE_3D_TO_2D * mean, RADIANCE_3D_TO_2D * se, len(P)
    return RADIANCE_3D_TO_2D * mean, RADIANCE_3D_TO_2D * se
