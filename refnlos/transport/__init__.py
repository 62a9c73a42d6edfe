"""Light transport: the Dr.Jit-vectorised 2D transient light tracer and NLOS capture.

Import drjit only through :mod:`refnlos.transport.backend`.
"""
from .render import render, render_progressive  # noqa: F401

__all__ = ["render", "render_progressive"]
from .fluence import render_fluence  # noqa: E402,F401

__all__.append("render_fluence")
