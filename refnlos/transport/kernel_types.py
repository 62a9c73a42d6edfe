"""The typed structures the transport kernels pass around (plain dataclasses: Dr.Jit PyTrees).

- :class:`SceneArrays` (``g`` in the kernels): the uploaded scene — segments, materials,
  microfacet tables, the BVH / direction-cell / occluder-list records and the devices — as
  opaque Dr.Jit arrays (:func:`refnlos.transport.tracer.upload`), plus the backend's array types.
- :class:`KernelConstants` (``c``): the run-time scalars of one capture (bounce and time window,
  devices, wall frame, scene box) as opaque Dr.Jit values, so that changing them does not
  recompile the kernel.
- :class:`KernelContext` (``K``): what one launch sees — the two above, the Python-level
  specialisation (feature flags, the material types compiled), the output accumulators and the
  lane → path assignment. :class:`FluenceContext` adds the fluence pictures' emitters and pixels.

Fields left ``None`` are absent for that scene or launch (no BVH, no cells, no temporal terms);
``dr.hint(x is not None, mode='scalar')`` tests select the code that is compiled.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List, Optional


@dataclass
class SceneArrays:
    """Scene arrays of one upload (float32 / uint32 opaque Dr.Jit arrays; N segments, M
    materials, S SPADs, L laser spots)."""

    # backend array types
    Float: Any = None
    UInt32: Any = None
    Bool: Any = None
    Array2f: Any = None
    Array2u: Any = None
    Array4f: Any = None
    Array4u: Any = None
    # segments, in kernel order (BVH order when there is a BVH); the wall among them
    seg_pe: Any = None          # (N, 4) p0, e = p1 − p0
    seg_inv_len: Any = None     # (N,) 1 / |e|
    seg_aux: Any = None         # (N, 2) 1 / |e|, back-face cull sign (0: not culled)
    seg_ng: Any = None          # (N, 2) geometric normal
    seg_n0: Any = None          # (N, 2) shading normal at p0
    seg_n1: Any = None          # (N, 2) shading normal at p1
    seg_mat: Any = None         # (N,) material index
    seg_closed: Any = None      # (N,) part of a closed opaque shape
    n_seg: Any = None
    wall_id: Any = None         # kernel index of the wall segment (NO_HIT without wall)
    # materials (kind ids: refnlos.materials)
    mat_kind: Any = None        # (M,)
    mat_albedo: Any = None      # (M,) the material type's albedo column
    mat_ior: Any = None         # (M,)
    mat_sell: Any = None        # (M, 6) Sellmeier B1..3, C1..3
    mat_mf: Any = None          # (M,) microfacet table index
    mf_g1: Any = None           # microfacet tables (refnlos.materials.microfacet)
    mf_vndf: Any = None
    mf_norm: Any = None
    mf_sigma: Any = None
    # acceleration: threaded BVH records, direction cells, occluder lists
    bvh: Any = None             # the host-side ThreadedBVH (None: brute force)
    item4: Any = None
    item2: Any = None
    n_nodes: Any = None
    node_base: Any = None
    cells: Any = None           # host-side DirectionCells (None: BVH or brute force)
    cell_origin: Any = None
    cell_start: Any = None
    cell_entry: Any = None
    cell_lb_scale: Any = None
    cell_n_bins: Any = None
    cell_bin_scale: Any = None
    occ: Any = None             # connect: shadow intervals (per pair first and count,
    #                             intervals) and the visible-SPAD table (per (segment, side)
    #                             first and count, entries: tracer.visible_spads)
    # devices
    spads: Any = None           # (S, 2)
    spots: Any = None           # (L, 2)
    n_spads: Any = None
    spad_sensor_dist: Any = None  # (S,) |x_s − x_s0|
    min_sensor_dist: float = 0.0  # Python float
    spad_inv_disc: Any = None   # (S,) 1 / wall length inside the capture disc (vicinity)

    def wall_index(self) -> int:
        """``wall_id`` as a Python int (it is uploaded as an opaque one-element array)."""
        w = self.wall_id
        return int(w[0]) if hasattr(w, "__getitem__") else int(w)


@dataclass
class KernelConstants:
    """Run-time constants of one capture (opaque Dr.Jit scalars / 2-vectors)."""

    bmin: Any = None            # recorded bounce window
    bmax: Any = None
    inv_dt: Any = None          # 1 / Δt (1/m OPL)
    t_start: Any = None         # m OPL
    n_bins: Any = None
    fal: Any = None             # 1: include |x0 − x1| and |x_s − x_s0|, else 0
    t_cull: Any = None          # time-window culling bound (m OPL)
    radius: Any = None          # vicinity capture radius (m)
    skip_bounce: Any = None     # bounce left to the deterministic quadrature (0: none)
    laser_origin: Any = None
    sensor_origin: Any = None
    wall_p0: Any = None
    wall_t: Any = None
    wall_n: Any = None
    spad_u0: Any = None         # uniform SPAD grid along the wall (vicinity lookup)
    spad_inv_du: Any = None
    spad_span: Any = None
    box_min: Any = None         # the absorbing scene box
    box_max: Any = None
    wall_mat: Any = None        # material index of the wall


@dataclass
class KernelContext:
    """Everything one launch of a transport kernel sees (``K``)."""

    T: Any = None               # backend type namespace (refnlos.runtime.backend.types)
    dr: Any = None              # the drjit module
    g: Optional[SceneArrays] = None
    c: Optional[KernelConstants] = None
    Float: Any = None
    UInt32: Any = None
    Bool: Any = None
    Array2f: Any = None
    # Python-level specialisation
    f: dict = field(default_factory=dict)    # feature flags (scene_data.material_features)
    materials: List[Any] = field(default_factory=list)     # material types compiled
    non_delta: List[Any] = field(default_factory=list)     # ... the non-delta ones
    transmissive: List[Any] = field(default_factory=list)  # ... the refracting ones
    wall_type: Any = None       # the wall's material type
    connect: bool = False       # connect estimator (else vicinity)
    mode: str = "single"
    spad_uniform: bool = False
    tally: bool = False
    extruded: bool = False
    wavelength_um: Any = None   # fixed wavelength of dispersive renders (None: sampled)
    tp: Any = None              # uploaded TemporalSpec (None: no temporal terms)
    spread: Any = None          # light spread (name, opaque cone angle, opaque width); None:
    #                             the laser (paths start at its spot)
    # outputs
    H: Any = None               # (rows × SPADs × bins) accumulator
    acc64: bool = False         # H in float64
    flux: Any = None            # tally: flux per bounce
    back: Any = None            # tally: back-face hits
    # lane → paths (path regeneration)
    first: Any = None
    count: Any = None
    per_spot: Any = None
    seeds: Any = None           # (state, sequence) batch seeds of the paths' streams
    tseeds: Any = None          # ... of the temporal-delay streams (tracer.path_rng)
    # connect estimator, compacted: the path loop records its connecting vertices here and a
    # second launch connects them (tracer.ConnectionRecords); None: connect inside the loop
    records: Any = None
    # connection thinning (refnlos.transport.thinning): opaque (p, 1 / p), None: p = 1
    connect_p: Any = None


@dataclass
class PixelGrid:
    """The fluence picture's pixel grid (opaque scalars; y1 is the top edge)."""

    x0: Any = None
    y1: Any = None
    sx: Any = None              # pixels per metre
    sy: Any = None
    W: Any = None
    H: Any = None
    inv_area: Any = None        # 1 / pixel area


@dataclass
class FluenceContext(KernelContext):
    """:class:`KernelContext` of the fluence pictures (emitter paths, track-length deposits)."""

    px: Optional[PixelGrid] = None
    box_min: Any = None
    box_max: Any = None
    max_bounces: Any = None
    em: Any = None              # emitter table (n × 8)
    em_cdf: Any = None
    n_em_py: int = 0
    power: Any = None
    gates: Any = None           # time gates (None: steady state)
    n_gates_py: int = 1
    img: Any = None
