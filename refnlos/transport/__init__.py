"""Light transport: the Dr.Jit-vectorised 2D transient light tracer and NLOS capture.

- :func:`render` / :func:`render_progressive`: the transient capture H (single, confocal,
  exhaustive) with the ``connect``, ``vicinity`` or ``deterministic`` estimator.
  Options: ``extruded=True`` (z-invariant 3D line-source transient, :mod:`.extrusion`),
  ``first_batch`` (resume), ``reproducible=True`` (bitwise-identical H); Sellmeier
  dielectrics get a wavelength per path (``wavelength_nm`` fixes it); temporal terms sampled
  inside the path integral: ``emitter_profile``, ``sensor_profile``, ``scattering_delays``
  (profiles of :mod:`.temporal`).
- :func:`render_fluence`: track-length fluence pictures of free-emitter scenes.

Import drjit only through :mod:`refnlos.runtime.backend`.

``refnlos.transport.backend`` and ``refnlos.transport.resources`` are the former homes of
:mod:`refnlos.runtime.backend` and :mod:`refnlos.runtime.resources`; they remain importable as
aliases of those modules (the same module objects) for existing code. New code imports
``refnlos.runtime`` (imaging must: it never imports transport).
"""
import sys as _sys

from ..runtime import backend as _runtime_backend
from ..runtime import resources as _runtime_resources

_sys.modules.setdefault(__name__ + ".backend", _runtime_backend)
_sys.modules.setdefault(__name__ + ".resources", _runtime_resources)
from .render import render, render_progressive  # noqa: F401
from .fluence import render_fluence  # noqa: F401
from .temporal import (DeltaProfile, ExponentialDelay, GateResponse,  # noqa: F401
                       GaussianProfile, TabulatedProfile)

__all__ = ["render", "render_progressive", "render_fluence", "DeltaProfile", "GaussianProfile",
           "ExponentialDelay", "GateResponse", "TabulatedProfile"]
