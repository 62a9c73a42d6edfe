"""refnlos: a reference framework for 2D (flatland) transient light transport and NLOS imaging.

Data flow: scene → light transport → capture (H) → noise → imaging → metrics / plots.

The top-level names are imported lazily, so ``import refnlos`` does not start Dr.Jit.
"""
__version__ = "0.1.0"

_API = ("load_scene", "render", "render_progressive", "render_fluence", "add_noise",
        "reconstruct", "save_capture", "load_capture", "save_image", "reconstruction_kwargs")


def __getattr__(name):
    if name in _API:
        from . import api

        return getattr(api, name)
    if name == "Capture":
        from .capture import Capture

        return Capture
    raise AttributeError(f"module 'refnlos' has no attribute {name!r}")


__all__ = list(_API) + ["Capture", "__version__"]
