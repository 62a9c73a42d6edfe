"""Every named option of refnlos, with its aliases: the one place they are spelled.

Each option is a :class:`Choice` enumeration whose values are the canonical names stored in scene
models, capture metadata and file formats (plain strings: ``Camera.TIME_GATED == "time-gated"``).
Aliases are matched after :func:`normalise` (case, spaces, ``-`` and ``_`` ignored), so
``"Time gated"``, ``"time_gated"`` and ``"TIMEGATED"`` are all ``"time-gated"``.

The scene model, the TOML and Flatland loaders, the API (``render``, ``reconstruct``), imaging,
the image writer and the CLI all resolve names through :meth:`Choice.canonical`, so a name that is
accepted in one place is accepted in every place and means the same thing there.

>>> from refnlos.options import Filter
>>> Filter.canonical("Laplacian of Gaussian")
'log'
>>> Filter.values()
('none', 'laplacian', 'log', 'phasor')

This module imports nothing but the standard library (``MaterialKind`` reads the material
registry, :mod:`refnlos.materials`, when called); every layer may use it.
"""
from __future__ import annotations

import enum
import re
from typing import Dict, Optional, Tuple

__all__ = ["normalise", "Choice", "Estimator", "CaptureMode", "Camera", "Filter", "ToneMap",
           "Backend", "Interpolation", "PhasorMethod", "MaterialKind", "LensShape", "LightSpread",
           "OPTIONS"]


def normalise(name: str) -> str:
    """The matching key of a name: lower case without spaces, ``-`` or ``_``."""
    return re.sub(r"[\s_\-]+", "", str(name).strip().lower())


class Choice(str, enum.Enum):
    """An option: its members are the canonical names; :data:`_ALIASES` maps other spellings
    to them. ``field`` is the option's name in error messages (``camera``, ``filter``, ...)."""

    @classmethod
    def values(cls) -> Tuple[str, ...]:
        """The canonical names, in declaration order."""
        return tuple(m.value for m in cls)

    @classmethod
    def aliases(cls) -> Dict[str, str]:
        """Every accepted spelling that is not a canonical name → its canonical name."""
        return dict(_ALIASES.get(cls, {}))

    @classmethod
    def names(cls) -> Tuple[str, ...]:
        """Every accepted name: the canonical names, then the aliases."""
        return cls.values() + tuple(a for a in cls.aliases() if a not in cls.values())

    @classmethod
    def lookup(cls, value) -> Optional[str]:
        """The canonical name of ``value`` (a canonical name or an alias), or None."""
        if isinstance(value, cls):
            return value.value
        if not isinstance(value, str):
            return None
        return _TABLES[cls].get(normalise(value))

    @classmethod
    def canonical(cls, value, field: Optional[str] = None, error=ValueError) -> str:
        """The canonical name of ``value``; raises ``error`` naming ``field`` and the allowed
        names when it is not one."""
        c = cls.lookup(value)
        if c is None:
            raise error(f"{field or cls.field}: {value!r} is not one of "
                        f"{', '.join(repr(v) for v in cls.values())}"
                        + (f" (aliases: {', '.join(repr(a) for a in cls.aliases())})"
                           if cls.aliases() else ""))
        return c

    @classmethod
    def argparse_type(cls):
        """An argparse ``type=`` that maps aliases to the canonical name (use with
        ``choices=cls.values()``; an unknown name is left for argparse to report)."""
        def convert(text: str) -> str:
            return cls.lookup(text) or text

        convert.__name__ = cls.field
        return convert

    def __str__(self) -> str:  # the plain name in messages and f-strings
        return self.value

    __format__ = lambda self, spec: format(self.value, spec)  # noqa: E731


class Estimator(Choice):
    """Capture estimator of the renderer (REFERENCE §4); ``auto``: per bounce order the
    cheapest (:func:`refnlos.transport.render.resolve_estimator`)."""

    AUTO = "auto"
    VICINITY = "vicinity"
    CONNECT = "connect"
    DETERMINISTIC = "deterministic"


class CaptureMode(Choice):
    """Laser/SPAD arrangement of a capture."""

    SINGLE = "single"
    CONFOCAL = "confocal"
    EXHAUSTIVE = "exhaustive"


class LightSpread(Choice):
    """How the light device of an NLOS scene emits (Flatland's ``light_source.spread``,
    REFERENCE §10): ``laser`` (one ray at the laser spot), ``point`` (isotropic), ``cone``
    (uniform in angle about the aim), ``beam`` (collimated, uniform across a width) or ``area``
    (a Lambertian strip across a width, facing the aim)."""

    LASER = "laser"
    POINT = "point"
    CONE = "cone"
    BEAM = "beam"
    AREA = "area"


class Camera(Choice):
    """Backprojection camera model (REFERENCE §5)."""

    CONFOCAL = "confocal"
    TIME_GATED = "time-gated"
    STEADY_STATE = "steady-state"


class Filter(Choice):
    """Reconstruction filter (on H: ``phasor``; on the image: ``laplacian``, ``log``)."""

    NONE = "none"
    LAPLACIAN = "laplacian"
    LOG = "log"
    PHASOR = "phasor"


class ToneMap(Choice):
    """Tone mapping of PNG images (the float image is never tone mapped)."""

    LINEAR = "linear"
    LOG = "log"
    SQRT = "sqrt"


class Backend(Choice):
    """Dr.Jit backend: ``llvm`` (CPU) or ``cuda`` (GPU)."""

    LLVM = "llvm"
    CUDA = "cuda"


class Interpolation(Choice):
    """Reading H between bins during backprojection."""

    LINEAR = "linear"
    NEAREST = "nearest"


class PhasorMethod(Choice):
    """Time convolution of the phasor filter."""

    FFT = "fft"
    DIRECT = "direct"


class MaterialKind:
    """Material types of the scene model: not an enumeration written here but the material
    registry (:mod:`refnlos.materials.registry`), so a registered material is a name everywhere.
    Same interface as :class:`Choice`; aliases are the types' declared aliases plus their
    Flatland names where those are no plain respelling."""

    field = "material type"

    @classmethod
    def _types(cls):
        from .materials import registry  # the registry imports nothing above this module

        return registry.types()

    @classmethod
    def values(cls) -> Tuple[str, ...]:
        return tuple(t.name for t in cls._types())

    @classmethod
    def aliases(cls) -> Dict[str, str]:
        out = {}
        for t in cls._types():
            for a in t.aliases:
                out[a] = t.name
        return out

    @classmethod
    def names(cls) -> Tuple[str, ...]:
        return cls.values() + tuple(a for a in cls.aliases() if a not in cls.values())

    @classmethod
    def lookup(cls, value) -> Optional[str]:
        if not isinstance(value, str):
            return None
        key = normalise(value)
        for t in cls._types():
            if key == normalise(t.name) or key in {normalise(a) for a in t.aliases}:
                return t.name
        return None

    canonical = classmethod(Choice.canonical.__func__)
    argparse_type = classmethod(Choice.argparse_type.__func__)


class LensShape(Choice):
    """Lens profiles of the scene model's ``Lens`` primitive."""

    BICONVEX = "biconvex"
    BICONCAVE = "biconcave"
    MENISCUS = "meniscus"
    PLANO_CONVEX = "plano_convex"
    PLANO_CONCAVE = "plano_concave"


#: Aliases (any spelling; matched after :func:`normalise`) → canonical name. They are the union
#: of the names the scene files (TOML and Flatland JSON), the API and the CLI accepted before this
#: module existed, so no name that worked anywhere stops working.
_ALIASES: Dict[type, Dict[str, str]] = {
    CaptureMode: {"non-confocal": "single"},
    Camera: {"transient": "time-gated", "conventional": "steady-state"},
    Filter: {"laplacian of gaussian": "log", "LoG": "log", "phasor-based": "phasor",
             "phasor fields": "phasor", "pf": "phasor"},
}

#: Field name used in error messages (the keyword argument / scene key of the option).
_FIELDS = {Estimator: "estimator", CaptureMode: "mode", Camera: "camera", Filter: "filter",
           ToneMap: "tone", Backend: "backend", Interpolation: "interpolation",
           PhasorMethod: "phasor_method", LensShape: "shape", LightSpread: "spread"}

#: Every option, by its field name.
OPTIONS = {f: c for c, f in _FIELDS.items()}
OPTIONS["material type"] = MaterialKind

_TABLES: Dict[type, Dict[str, str]] = {}
for _cls, _field in _FIELDS.items():
    _cls.field = _field
    _table = {normalise(m.value): m.value for m in _cls}
    for _alias, _target in _ALIASES.get(_cls, {}).items():
        assert _target in _cls.values(), (_cls, _alias)
        assert _table.get(normalise(_alias), _target) == _target, (_cls, _alias)
        _table[normalise(_alias)] = _target
    _TABLES[_cls] = _table
del _cls, _field, _table
