"""The render cache: captures stored by a content hash of everything that determines H.

The key of a render is :func:`render_key` = sha256 of the scene (its canonical TOML text, name
and description left out), the sample count, the seed, the estimator, the capture mode,
``reproducible=True`` (renders of a study are bitwise identical across thread counts, see
docs/reproducibility.md) and the refnlos version. Two studies that share a capture share its
file ``CACHE/<key>.h5`` (tal format). Files are written under a unique temporary name and
renamed into place, so concurrent workers and interrupted runs never leave a partial file.
The default cache folder is ``$REFNLOS_CACHE_DIR`` or ``~/.cache/refnlos/renders``; every worker
must see the same folder (one machine, or a shared file system).
"""
from __future__ import annotations

import os
import uuid
from pathlib import Path

from .spec import digest


def default_cache_dir() -> Path:
    env = os.environ.get("REFNLOS_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "refnlos" / "renders"


def render_key(scene) -> str:
    """Content hash of a render of ``scene`` with its own capture settings."""
    from .. import __version__
    from ..scene import dumps_toml

    text = dumps_toml(scene.replace(name="scene", description=""))
    c = scene.capture
    return digest(dict(scene=text, samples=c.samples, seed=c.seed, estimator=c.estimator,
                       mode=c.mode, reproducible=True, version=__version__))


def cached_render(scene, cache_dir, threads=None) -> str:
    """Path of the cached capture of ``scene``, rendering it first when missing."""
    from .. import api

    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    key = render_key(scene)
    path = cache_dir / f"{key}.h5"
    if path.is_file():
        return str(path)
    cap = api.render(scene, reproducible=True, threads=threads, progress=False)
    tmp = cache_dir / f".{key}.{uuid.uuid4().hex}.h5"
    api.save_capture(tmp, cap)
    os.replace(tmp, path)
    return str(path)
