"""The pictures the command line writes: the reconstruction figure (``image.png``: metre axes,
colour bar with quantity and unit, relay wall / SPADs / laser spot, mirror region hatched,
optionally the true geometry), the bare Flatland-style picture (``image_raw.png``, exactly what
:func:`refnlos.io.images.save_image` writes) and the scene picture (``scene.png``).

``refnlos run`` draws its figures in a *picture worker*: a process forked before the render
(before Dr.Jit is imported) that draws ``scene.png`` when it is not in the set-up cache, imports
matplotlib and warms it up while the parent renders, and then draws ``image.png`` from the
reconstruction it is sent while the parent writes ``image.npz`` and ``image_raw.png``.
Importing matplotlib and drawing the first figure take ~1 s of one core; the render of the
fig6 Bunny to 1 % takes about that, so the figure costs the command little wall time. Where a
fork is not safe (no ``fork``, macOS, Dr.Jit or another thread already running, as when
``main()`` is called from a program or a test) every picture is drawn in this process.
"""
from __future__ import annotations

import sys
import threading
from pathlib import Path
from typing import Optional

import numpy as np

#: Resolution of the figures the command line writes (dots per inch).
FIGURE_DPI = 150


def _say(path) -> None:
    print(f"wrote {path}")


def image_payload(rec) -> dict:
    """What the figure needs of a reconstruction, as plain picklable values."""
    from ..io.images import as_image_data

    d = as_image_data(rec)
    return dict(image=np.asarray(d.image), phase=None if d.phase is None else
                np.asarray(d.phase), x_m=d.x_m, y_m=d.y_m, camera=d.camera, filter=d.filter,
                params=dict(d.params))


def _image_data(payload: dict):
    from ..io.images import ImageData

    return ImageData(**payload)


def save_reconstruction_figure(path, rec, *, tone: str = "linear", overlay_scene=None,
                               setup=None, dpi: int = FIGURE_DPI) -> None:
    """The reconstruction figure (:func:`refnlos.plot.capture.save_reconstruction_png`)."""
    from .capture import save_reconstruction_png

    save_reconstruction_png(rec, path, overlay_scene=overlay_scene, setup=setup, tone=tone,
                            dpi=dpi)


def save_raw_png(path, rec, *, tone: str = "linear", overlay_scene=None) -> None:
    """The bare Flatland-style picture: one pixel per voxel, "hot", y up, normalised by the
    maximum (exactly what ``refnlos run`` wrote as ``image.png`` before it had axes)."""
    from ..io.images import save_image

    kw = {"tone": tone}
    if overlay_scene is not None:
        kw["overlay"] = overlay_scene
    save_image(path, rec, **kw)


def write_image_files(paths, rec, *, tone: str = "linear", overlay_scene=None, setup=None,
                      raw: bool = False) -> None:
    """Write ``rec`` to each path: data files as :func:`refnlos.io.images.save_image`, ``.png``
    as the figure (or the bare picture with ``raw``). Prints ``wrote PATH`` for each."""
    from ..io.images import save_image

    for out in paths:
        if str(out).lower().endswith(".png"):
            if raw:
                save_raw_png(out, rec, tone=tone, overlay_scene=overlay_scene)
            else:
                save_reconstruction_figure(out, rec, tone=tone, overlay_scene=overlay_scene,
                                           setup=setup)
        else:
            save_image(out, rec)
        _say(out)


# --------------------------------------------------------------------------------------------
# the picture worker
# --------------------------------------------------------------------------------------------


def fork_is_safe() -> bool:
    """Whether this process may fork a worker: Linux, no Dr.Jit loaded (its thread pool) and
    no other thread running."""
    return sys.platform.startswith("linux") and "drjit" not in sys.modules and \
        threading.active_count() == 1


def _warm_up() -> None:
    """Import the figure code and draw a small figure once (fonts, mathtext, Agg)."""
    import io

    from .capture import reconstruction_figure

    fig = reconstruction_figure(np.eye(8), legend=False)
    fig.savefig(io.BytesIO(), format="png", dpi=20)


def _worker_main(conn, scene, scene_path, overlay_scene, want_figure) -> None:
    """Body of the picture worker (see the module docstring)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle
    try:
        if scene_path is not None:
            try:
                from .scene import save_scene_png

                save_scene_png(scene, scene_path, cache=True)
                conn.send(("scene", None))
            except Exception as e:  # the parent draws it again and raises the error there
                conn.send(("scene", f"{type(e).__name__}: {e}"))
        if not want_figure:
            return
        # matplotlib's import (~0.5 s), while the parent renders
        import matplotlib.backends.backend_agg  # noqa: F401
        import matplotlib.colorbar  # noqa: F401
        import matplotlib.figure  # noqa: F401

        if not conn.poll(0):   # warm up only while the parent is still busy
            try:
                _warm_up()
            except Exception:
                pass
        job = conn.recv()
        if job is None:
            return
        try:
            save_reconstruction_figure(job["path"], _image_data(job["image"]),
                                       tone=job["tone"], overlay_scene=overlay_scene,
                                       setup=job["setup"])
            conn.send(("image", None))
        except Exception as e:
            conn.send(("image", f"{type(e).__name__}: {e}"))
    except (EOFError, OSError, KeyboardInterrupt):   # the parent went away
        pass
    finally:
        try:
            conn.close()
        except OSError:
            pass


class RunPictures:
    """The pictures of one ``refnlos run``: ``scene.png`` (before / beside the render),
    ``image.png`` (the figure, or the bare picture with ``raw``) and ``image_raw.png``.

    Use::

        pics = RunPictures(scene, folder, overlay_scene=..., raw=...)
        pics.start()               # before the render (forks the worker when safe)
        ... render ...
        pics.scene_done()          # scene.png is written (prints it)
        ... reconstruct ...
        pics.write_images(rec, tone=..., setup=...)   # image.npz, image.png, image_raw.png
        pics.close()
    """

    def __init__(self, scene, folder, *, overlay_scene=None, raw: bool = False):
        self.scene = scene
        self.folder = Path(folder)
        self.overlay_scene = overlay_scene
        self.raw = bool(raw)
        self.proc = None
        self.conn = None
        self._scene_pending = False
        self.scene_path = self.folder / "scene.png"
        self.image_path = self.folder / "image.png"
        self.raw_path = self.folder / "image_raw.png"
        self.npz_path = self.folder / "image.npz"

    # -- start / scene.png -------------------------------------------------------------------
    def start(self) -> None:
        from .scene import cached_scene_png, save_scene_png

        need_scene = True
        if cached_scene_png(self.scene, self.scene_path):
            _say(self.scene_path)
            need_scene = False
        want_figure = not self.raw
        if (need_scene or want_figure) and fork_is_safe():
            import multiprocessing as mp

            ctx = mp.get_context("fork")
            parent, child = ctx.Pipe()
            sys.stdout.flush()   # nothing buffered is copied into the child (and written twice)
            sys.stderr.flush()
            self.proc = ctx.Process(
                target=_worker_main, name="refnlos pictures", daemon=True,
                args=(child, self.scene, str(self.scene_path) if need_scene else None,
                      self.overlay_scene, want_figure))
            self.proc.start()
            child.close()
            self.conn = parent
            self._scene_pending = need_scene
            return
        if need_scene:
            save_scene_png(self.scene, self.scene_path, cache=True)
            _say(self.scene_path)

    def _reply(self, kind: str) -> Optional[str]:
        """The worker's reply ``kind``: None (done), an error text, or "lost" (it died)."""
        try:
            while not self.conn.poll(0.05):
                if not self.proc.is_alive() and not self.conn.poll(0):
                    return "lost"
            got, err = self.conn.recv()
        except (EOFError, OSError):
            return "lost"
        return err if got == kind else f"unexpected reply {got!r}"

    def scene_done(self) -> None:
        """Wait for ``scene.png`` from the worker (drawn here when the worker failed)."""
        if not self._scene_pending:
            return
        self._scene_pending = False
        if self._reply("scene") is not None:
            from .scene import save_scene_png

            save_scene_png(self.scene, self.scene_path, cache=True)
        _say(self.scene_path)

    # -- the reconstruction ------------------------------------------------------------------
    def write_images(self, rec, *, tone: str = "linear", setup=None) -> None:
        """Write ``image.npz``, ``image.png`` and (unless ``raw``) ``image_raw.png``."""
        from ..io.images import save_image

        sent = False
        if not self.raw and self.conn is not None and self.proc is not None and \
                self.proc.is_alive():
            from .setup import setup_of

            try:
                self.conn.send(dict(path=str(self.image_path), image=image_payload(rec),
                                    tone=tone, setup=setup_of(setup)))
                sent = True
            except (OSError, ValueError, TypeError, AttributeError):
                # (pickling a setup or the image failed: draw it here)
                sent = False
        save_image(self.npz_path, rec)
        _say(self.npz_path)
        if self.raw:
            save_raw_png(self.image_path, rec, tone=tone, overlay_scene=self.overlay_scene)
            _say(self.image_path)
            return
        save_raw_png(self.raw_path, rec, tone=tone, overlay_scene=self.overlay_scene)
        if not sent or self._reply("image") is not None:
            save_reconstruction_figure(self.image_path, rec, tone=tone,
                                       overlay_scene=self.overlay_scene, setup=setup)
        _say(self.image_path)
        _say(self.raw_path)

    def close(self) -> None:
        """End the worker (it exits when told, or when this process's end of the pipe
        closes)."""
        if self.conn is not None:
            try:
                if self.proc is not None and self.proc.is_alive():
                    self.conn.send(None)
            except (OSError, ValueError):
                pass
            try:
                self.conn.close()
            except OSError:
                pass
            self.conn = None
        if self.proc is not None:
            self.proc.join(timeout=5.0)
            if self.proc.is_alive():
                self.proc.terminate()
                self.proc.join(timeout=1.0)
            self.proc = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


__all__ = ["RunPictures", "write_image_files", "save_reconstruction_figure", "save_raw_png",
           "image_payload", "fork_is_safe", "FIGURE_DPI"]
