"""Build step: copy the built-in scenes into the wheel.

The top-level ``scenes/`` folder of the checkout is the source of truth for the built-in scene
files. ``build_py`` copies its TOML files and the data they reference (``scenes/data/``, with the
licence notes) into ``refnlos/_scenes/`` of the build tree, so that an installed wheel finds them
through :func:`refnlos.scene.builtin.scenes_dir`. The Flatland article configurations
(``scenes/flatland/``) serve the paper reproduction, which needs a checkout, and are not copied.
Everything else is declared in ``pyproject.toml``.
"""
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
SCENES = ROOT / "scenes"
#: Glob patterns (relative to scenes/) of the files the wheel carries.
SCENE_FILES = ("*.toml", "data/*")


def scene_files():
    """(source, path relative to scenes/) of every file the wheel carries."""
    out = []
    for pattern in SCENE_FILES:
        for src in sorted(SCENES.glob(pattern)):
            if src.is_file():
                out.append((src, src.relative_to(SCENES)))
    return out


class BuildPyWithScenes(build_py):
    """``build_py`` that also copies ``scenes/`` into ``refnlos/_scenes`` of the build tree."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return  # an editable install reads the checkout's scenes/ folder directly
        files = scene_files()
        if not files:
            raise SystemExit(f"setup.py: no scene files found in {SCENES} (is this a checkout?)")
        dest = Path(self.build_lib) / "refnlos" / "_scenes"
        for src, rel in files:
            target = dest / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, target)


setup(cmdclass={"build_py": BuildPyWithScenes})
