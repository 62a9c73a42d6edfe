"""refnlos.plot.scene's picture cache: a scene drawn with ``cache=True`` is written again from
the set-up cache, byte for byte, by :func:`cached_scene_png`; another scene, other settings or
the cache turned off miss."""
import dataclasses

import pytest

from refnlos.plot.scene import cached_scene_png, save_scene_png
from refnlos.scene.model import Diffuse, Scene, Segment, SpadArray


def _scene(y=0.2):
    return Scene(name="pic", objects=(Segment((0.5, y), (0.6, -0.1), Diffuse(0.5)),),
                 spads=SpadArray(count=8))


def test_a_drawn_scene_comes_back_from_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("REFNLOS_SETUP_CACHE_DIR", str(tmp_path / "cache"))
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    assert not cached_scene_png(_scene(), b)              # nothing drawn yet
    assert not b.exists()
    save_scene_png(_scene(), a, cache=True)
    assert cached_scene_png(_scene(), b)                  # an equal scene (another object)
    assert b.read_bytes() == a.read_bytes()
    assert b.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not cached_scene_png(_scene(y=0.21), tmp_path / "c.png")   # another scene
    assert not cached_scene_png(_scene(), tmp_path / "d.png", dpi=100)  # other settings
    assert not cached_scene_png(dataclasses.replace(_scene(), name="other"),
                                tmp_path / "e.png")


def test_without_cache_nothing_is_kept(tmp_path, monkeypatch):
    monkeypatch.setenv("REFNLOS_SETUP_CACHE_DIR", str(tmp_path / "cache"))
    save_scene_png(_scene(), tmp_path / "a.png")           # cache=False (the default)
    assert not cached_scene_png(_scene(), tmp_path / "b.png")
    monkeypatch.setenv("REFNLOS_SETUP_CACHE_DIR", "off")
    save_scene_png(_scene(), tmp_path / "c.png", cache=True)
    assert not cached_scene_png(_scene(), tmp_path / "d.png")
