"""The differentiable bounce-3 model of :mod:`refnlos.diff` (issue #33, first slice).

Model (REFERENCE §2, the same integrand as :mod:`refnlos.transport.deterministic`)::

    H[s, n] = Σ_nodes (ρ_w/2) cos θ_l · cos θ_y,l / r_ly · dl · (ρ_o/2)
              · cos θ_y,s cos θ_s / r_ys · (ρ_w/2) · G_n(τ),
    τ = fal·|x0 − x1| + r_ly + r_ys + fal·|x_s − x_s0|,
    G_n(τ) = ∫_{bin n} N(t; τ, σ) dt = ½ [erf((b_n − τ)/√2σ) − erf((a_n − τ)/√2σ)],

σ = pulse_fwhm_m / (2 √(2 ln 2)). Every hidden edge (the edges of Segment / Polyline / Polygon /
Circle objects, a circle as the engine's 256-gon) carries a FIXED number of midpoint nodes
y = p0 + (i + ½)/n · (p1 − p0), dl = |p1 − p0| / n: nodes are affine in the endpoints and their
count never changes with the parameters. Each node connects to the laser spot x1 (the scene's
laser ray on the wall) and to every SPAD; the Gaussian spans K = ⌈10 σ / Δt⌉ + 2 bins from
τ − 5σ, all deposits in one ``scatter_reduce``. No visibility between objects: a node is dark
only where the engine's local tests make it so (the SPAD / laser behind the node's lit side,
the back faces of closed shapes, points behind the wall).

Parameters live in one Dr.Jit array θ (width n_free + 1, the last entry a fixed 0 that the
constant coordinates point to); every coordinate and albedo is gathered from it, so new values
are new data, not new code: the kernels compile once per scene topology.
"""
from __future__ import annotations

import dataclasses
import math
import re
import time
from typing import Callable, Optional, Sequence

import numpy as np

from ..runtime.backend import drjit as _drjit, resolve_backend
from ..scene.model import Circle, Diffuse, Polygon, Polyline, Scene, Segment

dr = _drjit()

#: The default free parameters: the endpoints and the albedo of the first object.
DEFAULT_FREE = ("objects[0].p0", "objects[0].p1", "objects[0].material.albedo")
#: Nodes per object (split evenly over its edges, at least :data:`MIN_NODES_PER_EDGE` each).
NODES_PER_OBJECT = 1024
MIN_NODES_PER_EDGE = 8
#: Edges of a circle (as the engine's :func:`refnlos.scene.geometry.shape_edges`).
CIRCLE_SEGMENTS = 256
#: The Gaussian is cut at ± PULSE_CUT_SIGMAS σ (the mass beyond: 5.7e-7).
PULSE_CUT_SIGMAS = 5.0
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))

_PATH = re.compile(r"^objects\[(\d+)\]\.(p0|p1|center|radius_m|material\.albedo|"
                   r"points\[(\d+)\])(?:\.(x|y))?$")


def _types(dtype: str, backend: Optional[str] = None):
    name = resolve_backend(backend)
    if name == "cuda":
        import drjit.cuda.ad as m
    else:
        import drjit.llvm.ad as m
    if dtype in ("float64", np.float64, "f64"):
        return m.Float64, m.UInt32, m.Int32, m.Bool, np.float64
    if dtype in ("float32", np.float32, "f32"):
        return m.Float, m.UInt32, m.Int32, m.Bool, np.float32
    raise ValueError(f"dtype: {dtype!r} is not 'float64' or 'float32'")


# ------------------------------------------------------------------------------------------
# Parameters
# ------------------------------------------------------------------------------------------

def _point_of(obj, field, i):
    if field in ("p0", "p1", "center"):
        return getattr(obj, field)
    return obj.points[i]


class Parameters:
    """Free parameters of a scene addressed by path (:func:`parameters`).

    ``names``: one per scalar (``objects[0].p0.x`` …), ``values``: float64 NumPy vector,
    ``paths``: the paths as given, ``keys``: (object, field, point index, component) per
    scalar. :meth:`scene` rebuilds the Scene with other values."""

    def __init__(self, scene: Scene, free: Sequence[str]):
        if isinstance(free, str):
            free = (free,)
        self.base = scene
        self.paths = tuple(free)
        keys, names, values = [], [], []
        for p in self.paths:
            m = _PATH.match(p.strip())
            if not m:
                raise ValueError(
                    f"free: {p!r} is not a parameter path; use objects[k].p0 / .p1 (Segment), "
                    "objects[k].points[i] (Polyline, Polygon), objects[k].center / .radius_m "
                    "(Circle) or objects[k].material.albedo (Diffuse), optionally .x / .y")
            k, field, i, comp = int(m.group(1)), m.group(2), m.group(3), m.group(4)
            if k >= len(scene.objects):
                raise ValueError(f"free: {p!r}: the scene has {len(scene.objects)} objects")
            obj = scene.objects[k]
            ok = {"p0": Segment, "p1": Segment, "center": Circle, "radius_m": Circle,
                  "material.albedo": object}.get(field, (Polyline, Polygon))
            if not isinstance(obj, ok):
                raise ValueError(f"free: {p!r}: objects[{k}] is a {type(obj).__name__}")
            if field.startswith("points"):
                field, i = "points", int(i)
                if i >= len(obj.points):
                    raise ValueError(f"free: {p!r}: objects[{k}] has {len(obj.points)} points")
            else:
                i = None
            if field == "material.albedo":
                if not isinstance(obj.material, Diffuse):
                    raise ValueError(f"free: {p!r}: only a Diffuse albedo is a parameter")
                field = "albedo"
            scalar = field in ("radius_m", "albedo")
            if scalar and comp:
                raise ValueError(f"free: {p!r}: {field} has no .{comp}")
            comps = [None] if scalar else ([comp] if comp else ["x", "y"])
            for c in comps:
                key = (k, field, i, c)
                if key in keys:
                    raise ValueError(f"free: {p!r} repeats a parameter")
                keys.append(key)
                base = f"objects[{k}]." + {"albedo": "material.albedo", "points": f"points[{i}]"
                                            }.get(field, field)
                names.append(base + (f".{c}" if c else ""))
                if field == "albedo":
                    values.append(float(obj.material.albedo))
                elif field == "radius_m":
                    values.append(float(obj.radius_m))
                else:
                    values.append(float(_point_of(obj, field, i)["xy".index(c)]))
        self.keys = tuple(keys)
        self.names = tuple(names)
        self.values = np.asarray(values, np.float64)
        self.index = {key: j for j, key in enumerate(keys)}

    def __len__(self):
        return len(self.values)

    def __repr__(self):
        return "Parameters(" + ", ".join(f"{n}={v:.6g}" for n, v in zip(self.names, self.values)) \
            + ")"

    def with_values(self, values) -> "Parameters":
        """A copy holding ``values`` (same scene, same paths)."""
        p = object.__new__(Parameters)
        p.__dict__.update(self.__dict__)
        p.values = np.asarray(values, np.float64).reshape(len(self.values)).copy()
        return p

    def scene(self, values=None, base: Optional[Scene] = None) -> Scene:
        """The scene with the free parameters set to ``values`` (default: ``self.values``);
        ``base``: the scene to set them in (default: the scene they were read from)."""
        v = self.values if values is None else np.asarray(values, np.float64)
        base = self.base if base is None else base
        objs = list(base.objects)
        for (k, field, i, c), x in zip(self.keys, v):
            obj = objs[k]
            x = float(x)
            if field == "albedo":
                obj = dataclasses.replace(obj, material=dataclasses.replace(obj.material, albedo=x))
            elif field == "radius_m":
                obj = dataclasses.replace(obj, radius_m=x)
            else:
                pt = list(_point_of(obj, field, i))
                pt["xy".index(c)] = x
                if field == "points":
                    pts = list(obj.points)
                    pts[i] = tuple(pt)
                    obj = dataclasses.replace(obj, points=tuple(pts))
                else:
                    obj = dataclasses.replace(obj, **{field: tuple(pt)})
            objs[k] = obj
        return base.replace(objects=tuple(objs))


def parameters(scene: Scene, free: Sequence[str] = DEFAULT_FREE) -> Parameters:
    """The free parameters ``free`` (paths) of ``scene``: ``.names``, ``.values``,
    ``.scene(values)``."""
    return Parameters(scene, free)


def _as_params(scene, theta, free=DEFAULT_FREE) -> Parameters:
    if isinstance(theta, Parameters):
        return theta
    p = Parameters(scene, free)
    if theta is None:
        return p
    return p.with_values(theta)


# ------------------------------------------------------------------------------------------
# The fixed structure of the model (NumPy, per scene topology)
# ------------------------------------------------------------------------------------------

class _Affine:
    """A coordinate c0 + Σ coeff · θ[idx]."""

    def __init__(self, c0=0.0, terms=None):
        self.c0 = float(c0)
        self.terms = dict(terms or {})

    def __add__(self, o):
        t = dict(self.terms)
        for k, v in o.terms.items():
            t[k] = t.get(k, 0.0) + v
        return _Affine(self.c0 + o.c0, t)

    def scale(self, a):
        return _Affine(a * self.c0, {k: a * v for k, v in self.terms.items()})


class _Structure:
    """Edges (endpoint coordinates and albedo as affine maps of θ), nodes and the capture's
    constants of a scene; the arrays the Dr.Jit model gathers from."""

    def __init__(self, scene: Scene, theta: Parameters, pulse_fwhm_m: float,
                 nodes_per_object: int = NODES_PER_OBJECT, np_dtype=np.float64):
        self.np_dtype = np_dtype
        P = len(theta)
        self.n_free = P
        values = theta.values
        idx = theta.index

        def coord(k, field, i, c, value):
            j = idx.get((k, field, i, c))
            return _Affine(0.0, {j: 1.0}) if j is not None else _Affine(value)

        def point(k, field, i, pt):
            return (coord(k, field, i, "x", pt[0]), coord(k, field, i, "y", pt[1]))

        edges = []          # (P0, P1, albedo affine, closed, object)
        n_nodes = []
        if scene.wall is None:
            raise ValueError("scene.wall: refnlos.diff needs a relay wall")
        if not isinstance(scene.wall.material, Diffuse):
            raise ValueError("scene.wall.material: refnlos.diff supports a Diffuse wall only")
        if not scene.laser.is_laser:
            raise ValueError("scene.laser.spread: refnlos.diff supports the laser spread only")
        for k, obj in enumerate(scene.objects):
            if not isinstance(obj.material, Diffuse):
                raise ValueError(f"scene.objects[{k}].material: refnlos.diff supports Diffuse "
                                 f"only (got {type(obj.material).__name__})")
            alb = coord(k, "albedo", None, None, float(obj.material.albedo))
            cur = theta.scene(values, base=scene).objects[k]
            if isinstance(obj, Segment):
                pts = [point(k, "p0", None, cur.p0), point(k, "p1", None, cur.p1)]
                closed = False
            elif isinstance(obj, (Polyline, Polygon)):
                pts = [point(k, "points", i, p) for i, p in enumerate(cur.points)]
                closed = isinstance(obj, Polygon)
                if closed:
                    xy = np.asarray(cur.points, float)
                    area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1)
                                        - np.roll(xy[:, 0], -1) * xy[:, 1])
                    if area < 0:              # counter-clockwise, as the engine makes it
                        pts = pts[::-1]
            elif isinstance(obj, Circle):
                C = point(k, "center", None, cur.center)
                R = coord(k, "radius_m", None, None, float(cur.radius_m))
                a = np.linspace(0, 2 * np.pi, CIRCLE_SEGMENTS, endpoint=False)
                pts = [(C[0] + R.scale(math.cos(t)), C[1] + R.scale(math.sin(t))) for t in a]
                closed = True
            else:
                raise ValueError(f"scene.objects[{k}]: {type(obj).__name__} is not supported by "
                                 "refnlos.diff (Segment, Polyline, Polygon, Circle)")
            segs = list(zip(pts[:-1], pts[1:])) + ([(pts[-1], pts[0])] if closed else [])
            n_e = max(MIN_NODES_PER_EDGE, int(math.ceil(nodes_per_object / len(segs))))
            for a_, b_ in segs:
                edges.append((a_, b_, alb, closed, k))
                n_nodes.append(n_e)
        E = len(edges)
        if E == 0:
            raise ValueError("scene.objects: no hidden object")
        # affine tables: coordinates (p0x, p0y, p1x, p1y) and the albedo, T terms each
        affs = [[e[0][0], e[0][1], e[1][0], e[1][1], e[2]] for e in edges]
        T = max(1, max(len(a.terms) for row in affs for a in row))
        self.c0 = np.zeros((5, E))
        self.ti = np.full((5, T, E), P, np.uint32)      # index P: the fixed zero of θ
        self.tc = np.zeros((5, T, E))
        for e, row in enumerate(affs):
            for q, a in enumerate(row):
                self.c0[q, e] = a.c0
                for t, (j, c) in enumerate(a.terms.items()):
                    self.ti[q, t, e] = j
                    self.tc[q, t, e] = c
        self.sgn = np.array([-1.0 if e[3] else 1.0 for e in edges])  # closed: outward normal
        self.culled = np.array([bool(e[3]) for e in edges])
        n_nodes = np.asarray(n_nodes)
        self.node_edge = np.repeat(np.arange(E), n_nodes).astype(np.uint32)
        self.node_u = np.concatenate([(np.arange(n) + 0.5) / n for n in n_nodes])
        self.node_invn = np.repeat(1.0 / n_nodes, n_nodes)
        self.n_nodes = int(n_nodes.sum())
        self.n_edges = E
        # capture constants
        cap = scene.capture
        wall = scene.wall
        from ..transport.scene_data import laser_spots
        self.x1 = laser_spots(scene, "single")[0]
        self.wall_n = np.asarray(wall.normal, float)
        rho_w = float(wall.material.albedo)
        x0 = np.asarray(scene.laser.origin, float)
        xs0 = np.asarray(scene.sensor.origin, float)
        fal = 1.0 if cap.first_and_last else 0.0
        to_dev = self.x1 - x0
        self.t_first = fal * float(np.linalg.norm(to_dev))
        laser_ok = float(np.dot(-to_dev, self.wall_n) > 0)
        self.laser_w = 0.5 * rho_w * laser_ok
        spads = np.asarray(scene.spads.positions(), float).reshape(-1, 2)
        self.spads = spads
        ds = np.linalg.norm(xs0 - spads, axis=1)
        self.spad_w = 0.5 * rho_w * ((xs0 - spads) @ self.wall_n > 0)
        self.t_last = fal * ds
        self.n_spads = len(spads)
        self.n_bins = int(cap.n_bins)
        self.dt = float(cap.delta_t_m)
        self.t_start = float(cap.t_start_m)
        if not pulse_fwhm_m > 0:
            raise ValueError("pulse_fwhm_m: must be positive")
        self.sigma = float(pulse_fwhm_m) / FWHM_PER_SIGMA
        self.K = int(math.ceil(2 * PULSE_CUT_SIGMAS * self.sigma / self.dt)) + 2


# ------------------------------------------------------------------------------------------
# The Dr.Jit model
# ------------------------------------------------------------------------------------------

class _Model:
    def __init__(self, scene, theta: Parameters, pulse_fwhm_m=0.01, dtype="float64",
                 nodes_per_object=NODES_PER_OBJECT, backend=None):
        self.Float, self.UInt32, self.Int32, self.Bool, npd = _types(dtype, backend)
        self.theta = theta
        self.st = _Structure(scene, theta, pulse_fwhm_m, nodes_per_object, npd)
        self.npd = npd
        F, U = self.Float, self.UInt32
        st = self.st
        # constant tables (memory arrays: the same IR for every geometry of this topology)
        self.c0 = [F(st.c0[q].astype(npd)) for q in range(5)]
        self.ti = [[U(st.ti[q, t]) for t in range(st.ti.shape[1])] for q in range(5)]
        self.tc = [[F(st.tc[q, t].astype(npd)) for t in range(st.ti.shape[1])] for q in range(5)]
        self.sgn = F(st.sgn.astype(npd))
        self.culled = self.Bool(st.culled)
        self.node_edge = U(st.node_edge)
        self.node_u = F(st.node_u.astype(npd))
        self.node_invn = F(st.node_invn.astype(npd))
        self.spx = F(st.spads[:, 0].astype(npd))
        self.spy = F(st.spads[:, 1].astype(npd))
        self.spad_w = F(st.spad_w.astype(npd))
        self.t_last = F(st.t_last.astype(npd))
        op = lambda v: dr.opaque(F, float(v))    # noqa: E731  (scalars as opaque variables)
        self.x1 = (op(st.x1[0]), op(st.x1[1]))
        self.wn = (op(st.wall_n[0]), op(st.wall_n[1]))
        self.laser_w = op(st.laser_w)
        self.t_first = op(st.t_first)
        self.t_start = op(st.t_start)
        self.dt = op(st.dt)
        self.inv_dt = op(1.0 / st.dt)
        self.inv_s2 = op(1.0 / (math.sqrt(2.0) * st.sigma))
        self.cut = op(PULSE_CUT_SIGMAS * st.sigma / st.dt)

    def theta_array(self, values=None):
        v = self.theta.values if values is None else np.asarray(values, np.float64)
        return self.Float(np.concatenate([v, [0.0]]).astype(self.npd))

    def H(self, x):
        """The flat H (n_spads · n_bins, SPAD-major) of the parameter array ``x`` (width
        n_free + 1)."""
        F, U, I = self.Float, self.UInt32, self.Int32
        st = self.st
        S, B, K = st.n_spads, st.n_bins, st.K
        # edges
        q = []
        for k in range(5):
            v = self.c0[k]
            for t in range(len(self.ti[k])):
                v = v + self.tc[k][t] * dr.gather(F, x, self.ti[k][t])
            q.append(v)
        # nodes
        ne = self.node_edge
        p0x, p0y, p1x, p1y, alb = (dr.gather(F, v, ne) for v in q)
        sgn = dr.gather(F, self.sgn, ne)
        culled = dr.gather(self.Bool, self.culled, ne)
        ex, ey = p1x - p0x, p1y - p0y
        L = dr.sqrt(ex * ex + ey * ey)
        yx, yy = p0x + self.node_u * ex, p0y + self.node_u * ey
        dl = L * self.node_invn
        ngx, ngy = -sgn * ey / L, sgn * ex / L
        vx, vy = yx - self.x1[0], yy - self.x1[1]
        r_ly = dr.sqrt(vx * vx + vy * vy)
        dx, dy = vx / r_ly, vy / r_ly
        dn = dx * ngx + dy * ngy
        front = dn < 0
        nfx, nfy = dr.select(front, ngx, -ngx), dr.select(front, ngy, -ngy)
        cos_yl = dr.abs(dn)
        cos_l = dx * self.wn[0] + dy * self.wn[1]
        lit = (cos_yl > 0) & (cos_l > 0) & (~culled | front)
        beta = dr.select(lit, self.laser_w * cos_l * cos_yl / r_ly * dl * 0.5 * alb, 0.0)
        # node × SPAD pairs (node-major)
        j = dr.arange(U, st.n_nodes * S)
        node, s = j // S, j % S
        gx, gy = dr.gather(F, yx, node), dr.gather(F, yy, node)
        gnx, gny = dr.gather(F, nfx, node), dr.gather(F, nfy, node)
        xsx, xsy = dr.gather(F, self.spx, s), dr.gather(F, self.spy, s)
        wx, wy = xsx - gx, xsy - gy
        r = dr.sqrt(wx * wx + wy * wy)
        wx, wy = wx / r, wy / r
        cos_y = wx * gnx + wy * gny
        cos_s = -(wx * self.wn[0] + wy * self.wn[1])
        ok = (cos_y > 0) & (cos_s > 0)
        val = dr.select(ok, dr.gather(F, beta, node) * cos_y * cos_s / r
                        * dr.gather(F, self.spad_w, s), 0.0)
        tau = self.t_first + dr.gather(F, r_ly, node) + r + dr.gather(F, self.t_last, s)
        # deposits: K bins of the Gaussian per pair, one scatter_reduce
        jq = dr.arange(U, st.n_nodes * S * K)
        pair, kk = jq // K, jq % K
        tq = dr.gather(F, tau, pair)
        vq = dr.gather(F, val, pair)
        b0 = dr.floor((dr.detach(tq) - self.t_start) * self.inv_dt - self.cut)
        b = b0 + F(kk)
        lo = self.t_start + b * self.dt
        w = 0.5 * (dr.erf((lo + self.dt - tq) * self.inv_s2) - dr.erf((lo - tq) * self.inv_s2))
        okq = (b >= 0) & (b < B) & (dr.detach(vq) != 0)
        idx = dr.gather(U, s, pair) * B + U(dr.maximum(b, 0.0))
        H = dr.zeros(F, S * B)
        dr.scatter_reduce(dr.ReduceOp.Add, H, vq * w, idx, okq)
        return H


def _model(scene, theta, pulse_fwhm_m, dtype, kw):
    return _Model(scene, theta, pulse_fwhm_m, dtype, **kw)


# ------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------

def transient(scene: Scene, theta_or_values=None, pulse_fwhm_m: float = 0.01,
              dtype: str = "float64", free: Sequence[str] = DEFAULT_FREE, **kw):
    """The bounce-3 H of a ``single`` capture as a Dr.Jit AD array, flat of width
    n_spads · n_bins, SPAD-major: ``H[s * n_bins + n]`` (``.numpy().reshape(n_spads, n_bins)``
    is ``refnlos.render``'s ``capture.H`` layout and normalisation).

    ``theta_or_values``: a :class:`Parameters` (its values), a NumPy vector of values for
    ``free``, or a Dr.Jit array of width n_free + 1 (values and a trailing 0; enable its
    gradient to differentiate H, see :func:`theta_array`). ``pulse_fwhm_m``: the Gaussian pulse
    (FWHM, OPL metres) inside the model. ``nodes_per_object`` (keyword): quadrature nodes per
    object (default 1024, at least 8 per edge)."""
    if isinstance(theta_or_values, (Parameters, np.ndarray, list, tuple)) or theta_or_values is None:
        theta = _as_params(scene, theta_or_values, free)
        m = _model(scene, theta, pulse_fwhm_m, dtype, kw)
        return m.H(m.theta_array())
    theta = _as_params(scene, None, free)
    m = _model(scene, theta, pulse_fwhm_m, dtype, kw)
    return m.H(theta_or_values)


def theta_array(theta: Parameters, dtype="float64", grad=True):
    """θ as the Dr.Jit array :func:`transient` differentiates (values, then a fixed 0)."""
    F = _types(dtype)[0]
    x = F(np.concatenate([theta.values, [0.0]]).astype(_types(dtype)[4]))
    if grad:
        dr.enable_grad(x)
    return x


def transient_numpy(scene, theta_or_values=None, pulse_fwhm_m=0.01, dtype="float64", **kw):
    """:func:`transient` as a NumPy array (n_spads, n_bins)."""
    H = transient(scene, theta_or_values, pulse_fwhm_m, dtype, **kw)
    st_s = scene.spads.n_spads
    return H.numpy().astype(np.float64).reshape(st_s, -1)


def _value_and_jacobian(m: _Model, values):
    """(H (n_spads·n_bins,), J (n_spads·n_bins, n_free)) by forward mode: one pass per free
    parameter over a graph rebuilt from the same code (the same kernels)."""
    P = m.st.n_free
    x = m.theta_array(values)
    H = m.H(x)
    dr.eval(H)
    Hn = H.numpy().astype(np.float64)
    J = np.empty((len(Hn), P))
    for j in range(P):
        x = m.theta_array(values)
        dr.enable_grad(x)
        e = np.zeros(P + 1, m.npd)
        e[j] = 1.0
        Hj = m.H(x)
        dr.set_grad(x, m.Float(e))
        g = dr.forward_to(Hj)
        dr.eval(g)
        J[:, j] = g.numpy()
        dr.disable_grad(x)
    return Hn, J


def jacobian(scene: Scene, theta=None, pulse_fwhm_m: float = 0.01, dtype: str = "float64",
             free: Sequence[str] = DEFAULT_FREE, return_value: bool = False, **kw):
    """dH/dθ by forward-mode AD, NumPy (n_spads, n_bins, n_free) (with ``return_value``: also
    H as (n_spads, n_bins))."""
    theta = _as_params(scene, theta, free)
    m = _model(scene, theta, pulse_fwhm_m, dtype, kw)
    Hn, J = _value_and_jacobian(m, theta.values)
    S, B = m.st.n_spads, m.st.n_bins
    J = J.reshape(S, B, -1)
    return (Hn.reshape(S, B), J) if return_value else J


def value_and_grad(loss_fn: Callable, scene: Scene, theta=None, pulse_fwhm_m: float = 0.01,
                   dtype: str = "float64", free: Sequence[str] = DEFAULT_FREE, **kw):
    """(loss, dloss/dθ) by reverse-mode AD: ``loss_fn`` maps the Dr.Jit H (flat, as
    :func:`transient`) to a Dr.Jit scalar; the gradient is a NumPy vector (n_free,)."""
    theta = _as_params(scene, theta, free)
    m = _model(scene, theta, pulse_fwhm_m, dtype, kw)
    x = m.theta_array()
    dr.enable_grad(x)
    loss = loss_fn(m.H(x))
    dr.backward(loss)
    g = dr.grad(x)
    dr.eval(g)
    return float(np.asarray(dr.detach(loss).numpy()).ravel()[0]), \
        g.numpy().astype(np.float64)[:-1]


@dataclasses.dataclass
class FitResult:
    """The result of :func:`fit`: the fitted ``scene`` and ``values`` (``names`` as
    :class:`Parameters`), ``history``: one dict per iteration (``loss`` before the step,
    ``values`` after it, ``lambda``, ``seconds``), ``loss`` at the end."""
    scene: Scene
    values: np.ndarray
    names: tuple
    history: list
    loss: float
    parameters: Parameters


def fit(capture_H, init_scene: Scene, free: Sequence[str] = DEFAULT_FREE,
        pulse_fwhm_m: float = 0.01, loss: str = "l2", optimizer: str = "lm",
        iterations: int = 15, dtype: str = "float64", lam0: float = 1e-3,
        tol: float = 1e-12, callback: Optional[Callable] = None, **kw) -> FitResult:
    """Fit the free parameters of ``init_scene`` to ``capture_H`` ((n_spads, n_bins) or a
    Capture) by Levenberg–Marquardt on the forward-mode Jacobian of the model H.

    Loss ``l2``: Σ (H(θ) − capture_H)². A step solves (JᵀJ + λ diag JᵀJ) δ = −Jᵀr; it is taken
    when the loss drops (λ / 3), else λ × 4 and retried (up to 10 times)."""
    if loss != "l2":
        raise ValueError(f"loss: {loss!r}: only 'l2' is implemented")
    if optimizer != "lm":
        raise ValueError(f"optimizer: {optimizer!r}: only 'lm' is implemented")
    target = np.asarray(getattr(capture_H, "H", capture_H), np.float64).reshape(-1)
    theta = _as_params(init_scene, None, free)
    m = _model(init_scene, theta, pulse_fwhm_m, dtype, kw)
    if len(target) != m.st.n_spads * m.st.n_bins:
        raise ValueError(f"capture_H: {len(target)} values, the scene's capture has "
                         f"{m.st.n_spads} × {m.st.n_bins}")

    def primal(v):
        H = m.H(m.theta_array(v))
        dr.eval(H)
        return H.numpy().astype(np.float64)

    v = theta.values.copy()
    lam = float(lam0)
    history = []
    cur = None
    for it in range(iterations):
        t0 = time.perf_counter()
        Hn, J = _value_and_jacobian(m, v)
        r = Hn - target
        cur = float(r @ r)
        A = J.T @ J
        g = J.T @ r
        D = np.diag(np.maximum(np.diag(A), 1e-300))
        step_ok, new = False, cur
        for _ in range(10):
            try:
                delta = np.linalg.solve(A + lam * D, -g)
            except np.linalg.LinAlgError:
                lam *= 4.0
                continue
            v_new = v + delta
            r_new = primal(v_new) - target
            new = float(r_new @ r_new)
            if new < cur:
                v, step_ok = v_new, True
                lam = max(lam / 3.0, 1e-12)
                break
            lam *= 4.0
        history.append(dict(iteration=it, loss=cur, loss_after=new if step_ok else cur,
                            values=v.copy(), step=bool(step_ok), **{"lambda": lam},
                            seconds=time.perf_counter() - t0))
        if callback is not None:
            callback(history[-1])
        if not step_ok or (cur > 0 and (cur - new) <= tol * cur):
            break
    final = history[-1]["loss_after"] if history else cur
    return FitResult(scene=theta.scene(v), values=v, names=theta.names, history=history,
                     loss=final, parameters=theta.with_values(v))
