"""Message validation of the studio (no browser, no server): every malformed, oversized or
out-of-range message is a one-line MessageError naming the field; valid scenes round-trip
exactly."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from refnlos import api
from refnlos.studio.protocol import (MAX_MESSAGE_BYTES, PEEK_BYTES, MessageError,
                                     message_type, parse_message, scene_to_message)
from refnlos.studio.session import decode_frame, encode_frame, h_display, render_key

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", ["Bunny", "Line", "Two boxes", "Infinity mirror", "Lenses", "Cornell box"])
def test_scene_round_trip_is_exact(name):
    # The page edits the TOML dictionary of a scene; sending it back unchanged must give the
    # scene the loader built (dataclass equality: every coordinate, material and setting).
    scene = api.load_scene(name)
    msg = json.dumps({"type": "scene", "seq": 3, "scene": scene_to_message(scene)})
    out = parse_message(msg)
    assert out["seq"] == 3
    assert out["scene"] == scene


def _scene_msg(mutate=None, name="Line"):
    d = scene_to_message(api.load_scene(name))
    if mutate:
        mutate(d)
    return json.dumps({"type": "scene", "seq": 1, "scene": d})


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["capture"].update(delta_t_m=-0.003), "capture.delta_t_m"),
    (lambda d: d["capture"].update(n_bins=0), "capture.n_bins"),
    (lambda d: d["capture"].update(mode="sideways"), "capture.mode"),
    (lambda d: d["reconstruction"].update(resolution=[0, 10]), "reconstruction.resolution"),
    (lambda d: d["reconstruction"].update(extent=[1, 0, -1, 1]), "reconstruction.extent"),
    (lambda d: d["objects"][0].update(p1=d["objects"][0]["p0"]), "objects[0]"),
    (lambda d: d["objects"][0].update(p0=[1e300, 0.0]), "objects[0].p0"),
    (lambda d: d["objects"][0].update(material={"type": "diffuse", "albedo": 7}),
     "objects[0].material"),
    (lambda d: d["objects"][0].update(type="blob"), "objects[0].type"),
    (lambda d: d.update(colour="red"), "colour"),
    (lambda d: d["spads"].update(count=-4), "spads.count"),
    (lambda d: d["capture"].update(samples=10 ** 12), "capture.samples"),
])
def test_out_of_range_scene_names_the_field(mutate, field):
    with pytest.raises(MessageError) as e:
        parse_message(_scene_msg(mutate))
    msg = str(e.value)
    assert field in msg and "\n" not in msg


def _bunny_dict():
    d = scene_to_message(api.load_scene("Bunny"))
    assert d["objects"][0]["type"] == "segments" and len(d["objects"][0]["segments"]) == 779
    return d


def _loader(d):
    """The loader's verdict on a scene dictionary: the Scene, or its one-line error."""
    from refnlos.scene.errors import SceneError
    from refnlos.scene.toml_io import scene_from_dict

    try:
        return scene_from_dict(d, source="scene")
    except SceneError as e:
        return str(e)


def test_vectorised_segments_check_gives_the_loaders_scene():
    # the Bunny shifted by 1 cm with integer coordinates mixed in, between two small objects:
    # the fast path's Scene equals the loader's, object for object
    d = _bunny_dict()
    rows = d["objects"][0]["segments"]
    d["objects"][0]["segments"] = [[x + 0.01, y, x2 + 0.01, y2] for x, y, x2, y2 in rows]
    d["objects"][0]["segments"][3] = [0, 1, 1, 1]
    d["objects"][0]["material"] = {"type": "mirror", "reflectance": 0.9}
    d["objects"].insert(0, {"type": "segment", "p0": [0.1, 0.1], "p1": [0.2, 0.1]})
    d["objects"].append({"type": "segments", "segments": [[0.3, 0.3, 0.4, 0.4]]})
    d["objects"].append({"type": "circle", "center": [0.5, 0.5], "radius_m": 0.05})
    want = _loader(d)
    got = parse_message(json.dumps({"type": "scene", "seq": 1, "scene": d}))["scene"]
    assert got == want and len(got.objects) == 1 + 779 + 1 + 1
    assert got.objects[4].p0 == (0.0, 1.0) and type(got.objects[4].p0[0]) is float


@pytest.mark.parametrize("row", [
    [0.5, 0.5, 0.5, 0.5],            # zero length
    [0.5, 0.5, "0.6", 0.5],          # a string
    [0.5, 0.5, True, 0.5],           # a bool
    [0.5, 0.5, 0.6],                 # 3 numbers
    [0.5, 0.5, 2e6, 0.5],            # beyond MAX_COORDINATE_M
    [0.5, 0.5, 10 ** 400, 0.5],      # an int too large for a float
    {"x": 1},                        # not an array
])
def test_vectorised_segments_check_falls_back_to_the_loaders_error(row):
    d = _bunny_dict()
    d["objects"][0]["segments"][500] = row
    want = _loader(d)
    assert isinstance(want, str) and "segments[500]" in want, want
    with pytest.raises(MessageError) as e:
        parse_message(json.dumps({"type": "scene", "seq": 1, "scene": d}))
    assert str(e.value) == want
    # a bad material is named by the loader too (the fast path sends it one row)
    d = _bunny_dict()
    d["objects"][0]["material"] = {"type": "diffuse", "albedo": 7}
    with pytest.raises(MessageError) as e:
        parse_message(json.dumps({"type": "scene", "seq": 1, "scene": d}))
    assert str(e.value) == _loader(d)


def test_server_files_are_refused():
    # A scene may not make the server read a file: segments_csv names a path on the server.
    def mutate(d):
        d["objects"].append({"type": "segments_csv", "path": "/etc/passwd"})
    with pytest.raises(MessageError, match=r"objects\[1\].type.*server"):
        parse_message(_scene_msg(mutate))
    toml = '[[objects]]\ntype = "segments_csv"\npath = "../../secret.csv"\n'
    with pytest.raises(MessageError, match="server"):
        parse_message(json.dumps({"type": "upload", "seq": 1, "filename": "x.toml",
                                  "text": toml}))


@pytest.mark.parametrize("raw, needle", [
    ("not json", "JSON syntax"),
    ("[1, 2]", "JSON object"),
    ('{"type": "rm -rf"}', "type"),
    ('{"type": "scene", "seq": 1}', "scene: must be an object"),
    ('{"type": "scene", "seq": -1, "scene": {}}', "seq"),
    ('{"type": "scene", "seq": true, "scene": {}}', "seq"),
    ('{"type": "view", "fluence": "yes", "phase": false}', "view.fluence"),
    ('{"type": "view", "fluence": true, "phase": false, "x": 1}', "view.x"),
    ('{"type": "open", "seq": 1, "name": "../../etc/passwd"}', "open.name"),
    ('{"type": "upload", "seq": 1, "filename": "a.exe", "text": ""}', "upload.filename"),
    ('{"type": "upload", "seq": 1, "filename": "a.toml", "text": 5}', "upload.text"),
    ('{"type": "upload", "seq": 1, "filename": "a.toml", "text": "x = = 1"}', "TOML syntax"),
    ('{"type": "upload", "seq": 1, "filename": "a.json", "text": "{\\"scene\\": 1"}',
     "JSON syntax"),
    ('{"type": "scene", "seq": 1, "scene": {"capture": {"delta_t_m": NaN}}}', "NaN"),
    (b"\xff\xfe", "UTF-8"),
    ("[" * 100_000 + "]" * 100_000, "nested"),
])
def test_malformed_messages(raw, needle):
    with pytest.raises(MessageError) as e:
        parse_message(raw)
    assert needle in str(e.value)


def test_oversized_message_is_refused_before_parsing():
    big = '{"type": "upload", "seq": 1, "filename": "a.toml", "text": "' + \
        "#" * MAX_MESSAGE_BYTES + '"}'
    with pytest.raises(MessageError, match="limit"):
        parse_message(big)
    with pytest.raises(MessageError, match="limit"):
        parse_message(big.encode())


def test_upload_flatland_json_matches_the_loader():
    p = ROOT / "scenes/flatland/article_scenes/fig7/Confocal camera.json"
    out = parse_message(json.dumps({"type": "upload", "seq": 2, "filename": p.name,
                                    "text": p.read_text(encoding="utf-8-sig")}))
    ref = api.load_scene(str(p))
    # the same scene; its description names the upload, not a path on the server
    assert out["scene"] == ref.replace(description=out["scene"].description)
    assert str(ROOT) not in out["scene"].description


def test_upload_toml_matches_the_loader():
    p = ROOT / "scenes/two_boxes.toml"
    out = parse_message(json.dumps({"type": "upload", "seq": 2, "filename": "C:\\x\\" + p.name,
                                    "text": p.read_text()}))
    assert out["scene"] == api.load_scene(str(p))


def test_frame_round_trip_and_h_display_conserves_the_sum():
    rng = np.random.default_rng(1)
    H = rng.random((64, 3333)).astype(np.float32)
    Hd, k = h_display(H, 640)
    # 3333 bins in groups of k = ceil(3333/640) = 6: 556 columns, same total (float32 sums).
    assert k == 6 and Hd.shape == (64, 556)
    assert abs(Hd.sum(dtype=np.float64) - H.sum(dtype=np.float64)) < 1e-5 * H.sum()
    img = rng.random((144, 256)).astype(np.float32)
    header, arrays = decode_frame(encode_frame({"seq": 7}, {"image": img, "H": Hd}))
    assert header["seq"] == 7
    np.testing.assert_array_equal(arrays["image"], img)
    np.testing.assert_array_equal(arrays["H"], Hd)


def test_render_key_ignores_only_the_reconstruction():
    s = api.load_scene("Line")
    rs = s.reconstruction
    import dataclasses

    s2 = s.replace(reconstruction=dataclasses.replace(rs, gate_time_m=0.5, camera="time-gated"))
    assert render_key(s2) == render_key(s)
    s3 = s.with_capture(n_bins=100)
    assert render_key(s3) != render_key(s)


def test_message_type_peeks_without_validating():
    # the server drops queued scene edits superseded by a later one; it tells them apart by
    # this cheap peek, which never raises
    assert message_type(_scene_msg()) == "scene"
    assert message_type('{"type": "view", "fluence": 1}') == "view"   # invalid, but a view
    for raw in ("nope", "[1]", '{"type": 5}', b"\xff", None, "{" * 10_000,
                '{"type": "scene", "x": "' + "a" * PEEK_BYTES + '"}'):
        assert message_type(raw) is None


def test_engine_lock_serves_in_arrival_order():
    # tabs take turns on the engine: a thread that releases the lock and asks again waits
    # behind the ones already waiting
    import threading
    import time

    from refnlos.studio.session import _TicketLock

    lock, order = _TicketLock(), []

    def worker(name):
        for _ in range(3):
            with lock:
                order.append(name)
                time.sleep(0.01)

    with lock:
        ts = [threading.Thread(target=worker, args=(n,)) for n in "ab"]
        ts[0].start()
        time.sleep(0.05)
        ts[1].start()
        time.sleep(0.05)
    for t in ts:
        t.join(10)
    assert order == list("ababab")


# ---------------------------------------------------------------------------- issue #34
@pytest.mark.parametrize("name", ["Line", "Circle", "Box", "Three segments", "Infinity mirror",
                                  "Rotated segment", "Two boxes", "Bunny", "Lenses", "Prism",
                                  "Cornell box"])
def test_every_builtin_opens_through_the_file_guard(name):
    # The Bunny's segments CSV is read with os.open + os.fdopen: the guard saw the path, and
    # refused the descriptor ("the scene asks the server to read a file"): the page's menu
    # could not open the Bunny.
    out = parse_message(json.dumps({"type": "open", "seq": 4, "name": name}))
    assert out["scene"] == api.load_scene(name)


def test_a_json_null_is_named_in_json_words():
    with pytest.raises(MessageError) as e:
        parse_message(_scene_msg(lambda d: d["objects"][0].update(
            material={"type": "dielectric", "ior": None})))
    assert str(e.value).startswith("scene: objects[0].material.ior = null:")
    assert "None" not in str(e.value)


def test_a_flatland_upload_with_null_is_named_in_json_words():
    from refnlos.studio.protocol import scene_from_upload

    src = json.loads((ROOT / "scenes/flatland/article_scenes/fig10/Diffuse.json")
                     .read_text(encoding="utf-8-sig"))
    src["scene"] = {"name": "Line modified", "hidden_mat": "Dielectric", "hidden_ior": None,
                    "feature_size": "40 cm", "wall_mat": "Diffuse"}
    with pytest.raises(MessageError) as e:
        scene_from_upload("glass.json", json.dumps(src))
    assert "hidden_ior = null" in str(e.value) and "NoneType" not in str(e.value)


@pytest.mark.parametrize("extent, ok", [([-1e6, 1.78, -1.0, 1.0], False),
                                        ([-1.78, 1.78, -1.0, 1e3], False),
                                        ([-17.0, 17.0, -9.0, 9.0], True),
                                        ([0.0, 1.0, 0.0, 0.5], True)])
def test_an_extent_far_outside_the_scene_is_refused(extent, ok):
    msg = _scene_msg(lambda d: d["reconstruction"].update(extent=extent))
    if ok:
        assert parse_message(msg)["scene"].reconstruction.extent == tuple(extent)
    else:
        with pytest.raises(MessageError) as e:
            parse_message(msg)
        assert "reconstruction.extent" in str(e.value) and "\n" not in str(e.value)


def test_facet_message_uses_flatlands_rule_on_one_page_object():
    from refnlos.scene.facets import facet_segment

    d = scene_to_message(api.load_scene("Three segments"))
    out = parse_message(json.dumps({"type": "facet", "seq": 2, "scene": d, "object": 1,
                                    "feature_size_m": 0.04}))
    src = api.load_scene("Three segments")
    s = out["scene"]
    assert s.objects[0] == src.objects[0] and s.objects[2] == src.objects[2]
    assert s.objects[1].points == facet_segment(src.objects[1].p0, src.objects[1].p1, 0.04)
    # a segments object (the Bunny) is one page object: its index is the page's
    b = scene_to_message(api.load_scene("Bunny"))
    out = parse_message(json.dumps({"type": "facet", "seq": 2, "scene": b, "object": 0,
                                    "feature_size_m": 0.002}))
    assert len(out["scene"].objects) == 779
    for bad, needle in [({"object": 5}, "facet.object"), ({"object": True}, "facet.object"),
                        ({"feature_size_m": 0}, "facet.feature_size_m"),
                        ({"feature_size_m": 1e-9}, "more than the studio makes")]:
        m = {"type": "facet", "seq": 2, "scene": d, "object": 1, "feature_size_m": 0.04}
        m.update(bad)
        with pytest.raises(MessageError) as e:
            parse_message(json.dumps(m))
        assert needle in str(e.value)


def test_view_message_takes_the_overlay_flag():
    out = parse_message('{"type": "view", "fluence": false, "phase": true, "overlay": true}')
    assert out == {"type": "view", "fluence": False, "phase": True, "overlay": True}
    assert parse_message('{"type": "view", "fluence": false, "phase": false}')["overlay"] is False
    with pytest.raises(MessageError):
        parse_message('{"type": "view", "fluence": false, "phase": false, "overlay": 1}')
