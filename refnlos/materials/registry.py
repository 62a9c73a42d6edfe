"""The material registry: every material type of refnlos, declared once.

A material type is a :class:`MaterialType`: its scene dataclass (plain data, in the scene model),
its parameters (:class:`Param`: name, default, validation range), its flags (delta, transmissive,
rough, allowed on the relay wall) and its kernel functions ``sample`` and ``eval`` (Dr.Jit code
that takes the kernel context ``K`` and gets Dr.Jit from it as ``K.dr``, so that this package
imports no Dr.Jit). Registration (:func:`register`) gives it its kind id, the small integer the
kernels dispatch on, and its feature flag ``has_<name>``: a kernel compiles a material's code only
when the scene uses it (Python-level specialisation).

Names and aliases are resolved by ``refnlos.options.MaterialKind`` (which reads this registry).
Everything that knows materials asks this module: the scene model (``MATERIAL_TYPES``), the TOML
and Flatland loaders, validation, the options (``refnlos.options.MaterialKind``), the scene
arrays and feature flags, the tracer, the deterministic estimator, temporal delays and plots.

Kernel interface (``K``: the kernel context; ``v``: a :class:`Vertex`)::

    sample(K, v, u1, u2) -> (wo, weight, n_next)   # n_next None: the medium does not change
    eval(K, v, i, o, n) -> f(i, o)                  # non-delta materials only; n: the normal on
                                                    # the side of i and o (0 elsewhere)

``weight`` is f |cos θo| / pdf; ``i`` points toward the light, ``o`` is the outgoing direction.
"""
from __future__ import annotations

import dataclasses
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple

__all__ = ["Param", "MaterialType", "Vertex", "register", "unregister", "registered", "get",
           "of", "by_kind", "types", "TYPES", "ALIASES"]


@dataclass(frozen=True)
class Param:
    """One parameter of a material type.

    ``kind``: ``"number"`` (a float) or ``"triple"`` (None or 3 floats). ``lo``/``hi``: the
    validation range (``lo_open``: lo excluded); ``what``/``example``: the wording of the error
    message ("must be an albedo in [0, 1], e.g. 0.5")."""

    name: str
    default: Any
    lo: Optional[float] = None
    hi: Optional[float] = None
    lo_open: bool = False
    what: str = "a number"
    example: str = ""
    kind: str = "number"


@dataclass
class Vertex:
    """The scattering vertex as the material kernels see it (Dr.Jit arrays, one per lane).

    d: incoming travel direction; ng: geometric normal; nf: ng flipped to the side d comes from;
    seg, hit_u: segment index and position on it (shading normals); n_cur: current medium index;
    m, kind: material index and kind id; alb: the material's albedo column; tab, sig: microfacet
    table index and roughness (rough materials); lam: the path wavelength in µm (dispersive
    renders) or None."""

    d: Any = None
    ng: Any = None
    nf: Any = None
    seg: Any = None
    hit_u: Any = None
    n_cur: Any = None
    m: Any = None
    kind: Any = None
    alb: Any = None
    tab: Any = None
    sig: Any = None
    lam: Any = None


@dataclass
class MaterialType:
    """A material type (see the module docstring). ``kind`` is set by :func:`register`.

    name: canonical type name (TOML ``type``, ``material_kind``); cls: the scene dataclass;
    params: its fields, in order; aliases: other accepted names (matched like every option,
    case, spaces, ``-``, ``_`` ignored); flatland_name: its name in Flatland JSON (or None);
    is_delta: a Dirac BSDF (no eval; never connected); transmissive: refracts (has an ``ior``,
    not back-face culled); rough: uses the microfacet tables (has a ``roughness``); wall_ok:
    may be the relay-wall material (non-delta with an eval); albedo_param: the parameter stored
    in the kernels' albedo column (None: 1), or ``albedo_of(m)``, a rule computing it; colour: in scene figures; check: extra validation,
    ``check(m) -> None or (parameter, value, message)``; sellmeier: ``sellmeier(m) -> None or
    (B1, B2, B3, C1, C2, C3)``; presets: TOML keys naming a parameter set
    (``{"sellmeier": {"bk7": {"sellmeier_b": ..., "sellmeier_c": ...}}}``)."""

    name: str
    cls: type
    params: Tuple[Param, ...]
    sample: Callable
    eval: Optional[Callable] = None
    aliases: Tuple[str, ...] = ()
    flatland_name: Optional[str] = None
    is_delta: bool = False
    transmissive: bool = False
    rough: bool = False
    albedo_param: Optional[str] = None
    colour: str = "#7f7f7f"
    check: Optional[Callable] = None
    sellmeier: Optional[Callable] = None
    presets: Dict[str, Dict[str, Dict[str, Any]]] = field(default_factory=dict)
    albedo_of: Optional[Callable] = None
    kind: int = -1

    @property
    def flag(self) -> str:
        """The kernel feature flag of this material (``"has_" + name``)."""
        return "has_" + self.name

    @property
    def wall_ok(self) -> bool:
        return not self.is_delta and self.eval is not None

    def albedo(self, m) -> float:
        """The kernels' albedo column of material ``m``: ``albedo_of(m)`` when the type gives
        a rule, else its ``albedo_param`` (1 without one)."""
        if self.albedo_of is not None:
            return float(self.albedo_of(m))
        return 1.0 if self.albedo_param is None else float(getattr(m, self.albedo_param))

    def ior(self, m) -> float:
        return float(m.ior) if self.transmissive else 1.0


#: name → MaterialType, in kind order (kind id = position). The scene model's MATERIAL_TYPES is
#: the name → dataclass view :data:`TYPES`.
_REGISTRY: Dict[str, MaterialType] = {}
#: name → scene dataclass, live (the scene model re-exports it as ``MATERIAL_TYPES``).
TYPES: Dict[str, type] = {}
#: alias → canonical name.
ALIASES: Dict[str, str] = {}


def register(mt: MaterialType) -> MaterialType:
    """Register a material type; its kind id is the next free integer. Returns it."""
    if mt.name in _REGISTRY:
        raise ValueError(f"material type {mt.name!r} is already registered")
    if any(t.cls is mt.cls for t in _REGISTRY.values()):
        raise ValueError(f"material class {mt.cls.__name__} is already registered")
    fields = [f.name for f in dataclasses.fields(mt.cls)]
    if fields != [p.name for p in mt.params]:
        raise ValueError(f"material {mt.name!r}: params {[p.name for p in mt.params]} must be "
                         f"the fields of {mt.cls.__name__} in order ({fields})")
    if not mt.is_delta and mt.eval is None:
        raise ValueError(f"material {mt.name!r}: a non-delta material needs an eval function")
    mt.kind = len(_REGISTRY)
    _REGISTRY[mt.name] = mt
    TYPES[mt.name] = mt.cls
    for a in mt.aliases:
        ALIASES[a] = mt.name
    return mt


def unregister(name: str) -> None:
    """Remove the most recently registered type ``name`` (tests: toy materials)."""
    if not _REGISTRY or list(_REGISTRY)[-1] != name:
        raise ValueError(f"only the last registered material can be removed (not {name!r})")
    mt = _REGISTRY.pop(name)
    TYPES.pop(name)
    for a in mt.aliases:
        ALIASES.pop(a, None)


@contextmanager
def registered(mt: MaterialType):
    """``with registered(MaterialType(...)):`` — a material type for the block's duration."""
    register(mt)
    try:
        yield mt
    finally:
        unregister(mt.name)


def types() -> List[MaterialType]:
    """Every registered material type, in kind order."""
    return list(_REGISTRY.values())


def get(name: str) -> MaterialType:
    """The material type of a canonical name (KeyError otherwise)."""
    return _REGISTRY[name]


def of(material) -> MaterialType:
    """The material type of a material instance (TypeError when it is none)."""
    for mt in _REGISTRY.values():
        if type(material) is mt.cls:
            return mt
    raise TypeError(f"not a refnlos material: {material!r}")


def by_kind(kind: int) -> MaterialType:
    """The material type of a kind id."""
    return list(_REGISTRY.values())[int(kind)]
