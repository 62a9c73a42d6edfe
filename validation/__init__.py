"""Independent references for refnlos (NumPy/SciPy; optional Mitsuba/mitransient).

- :mod:`validation.analytic`: deterministic quadrature of the third / fourth bounce of straight
  diffuse segments (no drjit).
- :mod:`validation.extruded_mitsuba`: the z-invariant 3D Mitsuba/mitransient scene of a 2D scene
  (imports mitsuba lazily; needs the ``validation`` extra).
"""
from . import analytic  # noqa: F401
