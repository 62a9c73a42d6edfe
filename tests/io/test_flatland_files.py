"""Flatland's download files (REFERENCE §10; Flatland's src/tantalum-transient.js): files built
here by hand following the format's rules are imported and checked value by value against
expectations computed here (SPAD order, positions, laser spot, bins, the sensor factor w_s and
the scale relation H_flatland ≈ kappa·N·w_s·H); exports are parsed here without refnlos's
reader; bad input fails with one line naming the line / value or field and the fix."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from refnlos.capture import Capture
from refnlos.cli import main
from refnlos.io.flatland_files import (KAPPA_NOMINAL, FlatlandFileError, js_number,
                                       parse_value, read_reconstruction,
                                       read_transient_signal)
from refnlos.io.hdf5 import read_capture
from refnlos.io.images import ImageData, load_image, save_image

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "flatland"
LOOK_AT = [1.1988720173535785, 0]


def config(method="Non-confocal", n=4, bounds=(-0.5, 0.5), dt=0.003, tmax=0.03, paths=1000,
           origin=None, resolution="5x3", camera="Confocal", filt=None, name="Line"):
    cap = {"method": method, "num_spads": n, "spad_boundaries": list(bounds), "delta_t": dt,
           "max_time": tmax, "bounces_saved": [3, 11], "sample_count": f"{paths} light paths"}
    if origin is not None:
        cap["origin"] = list(origin)
    return {"scene": {"name": name},
            "light_source": {"spread": "Laser", "origin": [0, -0.6], "look_at": LOOK_AT},
            "capture": cap,
            "reconstruction": {"resolution": resolution, "camera_model": {"type": camera},
                               "instant": 0, "time": "0 m",
                               "filter": filt or {"type": "Phasor-based", "wl": "6 cm",
                                                  "sigma": "3 cm"}},
            "superimpose_geometry": False}


def write(folder: Path, name: str, text: str) -> Path:
    p = folder / name
    p.write_bytes(text.encode("utf-8"))
    return p


def write_config(folder: Path, cfg: dict, name="Transient.json") -> Path:
    return write(folder, name, json.dumps(cfg, indent=1))


#: Line r of the hand-built signal (Flatland's order: line 0 is the top SPAD), 10 bins each,
#: numbers written as JavaScript writes them (plain 1e-6 .. 1e21, else 2e-7 / 3.4e+38).
SIGNAL_LINES = [
    "0,1.5,2e-7,0.10000000149011612,3.4028234663852886e+38,1.401298464324817e-45,12345.678,0,"
    "7,0.000001",
    "0,0,0,0,0,2.5,0,0,0,1e-10",
    "1,2,3,4,5,6,7,8,9,10",
    "0.25,0,0,0,0,0,0,0,0,4.5e-8",
]


def signal_text(lines=SIGNAL_LINES) -> str:
    return "".join(ln + "\n" for ln in lines)   # no trailing comma; \n after every line


def expected_raw(lines=SIGNAL_LINES) -> np.ndarray:
    """float32 of every number, lines in Flatland's order."""
    return np.array([[np.float32(float(t)) for t in ln.split(",")] for ln in lines],
                    dtype=np.float32)


def cos_to_sensor(y, sensor=(0.0, -0.6)):
    """cos θ_s for the SPAD (1.2, y): wall normal (−1, 0) · (x_s0 − x_s)/|x_s0 − x_s|."""
    vx, vy = sensor[0] - 1.2, sensor[1] - y
    return (-vx) / math.hypot(vx, vy)


def one_line_error(capsys, args, *needles):
    try:
        rc = main([str(a) for a in args])
    except SystemExit as e:
        rc = e.code
    out, err = capsys.readouterr()
    assert rc == 2, (out, err)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# -- JavaScript numbers ---------------------------------------------------------------------
@pytest.mark.parametrize("x, js", [
    (0.0, "0"), (-0.0, "0"), (1.0, "1"), (100.0, "100"), (1234567.0, "1234567"),
    (0.1, "0.1"), (123.456, "123.456"), (-2.5e-10, "-2.5e-10"), (1e-7, "1e-7"),
    (1.5e-7, "1.5e-7"), (0.000001, "0.000001"), (0.0000015, "0.0000015"),
    (1e20, "100000000000000000000"), (1e21, "1e+21"), (1.5e21, "1.5e+21"),
    (float(np.float32(0.1)), "0.10000000149011612"), (5e-324, "5e-324"),
    (1.7976931348623157e308, "1.7976931348623157e+308"), (float("nan"), "NaN"),
    (float("inf"), "Infinity"), (float("-inf"), "-Infinity"),
])
def test_js_number_is_ecmascript_number_to_string(x, js):
    """String(x) in JavaScript (ECMA-262 Number::toString), e.g. String(1e-7) === "1e-7",
    String(0.000001) === "0.000001", String(1e21) === "1e+21"."""
    assert js_number(x) == js


def test_parse_value_reads_what_flatland_writes():
    assert parse_value("1.5+2i") == complex(1.5, 2)
    assert parse_value("1e-7-2.5e-8i") == complex(1e-7, -2.5e-8)
    assert parse_value("-0.5") == complex(-0.5, 0)
    assert parse_value("3.4028234663852886e+38") == complex(3.4028234663852886e+38, 0)
    for bad in ("1.2.3", "1+2", "i", "", "1e", "1+2j"):
        with pytest.raises(ValueError):
            parse_value(bad)


# -- import: transient signal --------------------------------------------------------------------
def test_import_signal_built_by_the_rules(tmp_path, capsys):
    """4 SPADs over y ∈ [−0.5, 0.5]: Flatland's line r is the SPAD at y = 0.5 − (r + ½)/4,
    so refnlos's SPAD s (y = −0.5 + (s + ½)/4) is line 3 − s; bins of 0.03 / 10 = 0.003 m
    from t = 0; the laser spot where (0, −0.6) → (1.19887.., 0) meets x = 1.2; N = 1000."""
    cfg = write_config(tmp_path, config())
    csv = write(tmp_path, "Transient_signal.csv", signal_text())
    cap = read_transient_signal(csv, cfg)
    raw = expected_raw()
    assert cap.mode == "single" and cap.H.dtype == np.float32 and cap.H.shape == (4, 10)
    # bit for bit, rows reversed
    assert np.array_equal(cap.H.view(np.uint32), raw[::-1].view(np.uint32))
    y = -0.5 + (np.arange(4) + 0.5) / 4
    assert np.allclose(cap.spad_points, np.stack([np.full(4, 1.2), y], axis=1), atol=1e-15)
    assert np.allclose(cap.spad_normals, [[-1.0, 0.0]] * 4)
    ly = -0.6 + 0.6 * 1.2 / 1.1988720173535785
    assert cap.laser_points == pytest.approx(np.array([[1.2, ly]]), abs=1e-12)
    assert tuple(cap.laser_origin) == (0.0, -0.6) and tuple(cap.sensor_origin) == (0.0, -0.6)
    assert (cap.delta_t_m, cap.t_start_m, cap.first_and_last, cap.samples) == \
        (0.003, 0.0, True, 1000)
    m = cap.metadata
    assert m["bounce_min"] == 3 and m["bounce_max"] == 11
    assert m["scene_format"] == "flatland-json" and json.loads(m["scene_text"]) == config()
    assert m["H_unit"].startswith("Flatland raw")
    f = m["flatland"]
    assert f["scale"] == "flatland" and f["paths_per_laser_spot_N"] == 1000
    assert f["kappa_range"] == [0.083, 0.092] and f["kappa"] == KAPPA_NOMINAL
    assert f["relation"] == "H_flatland[s, n] ≈ kappa · N · w_s · H_refnlos[s, n]"
    assert f["sensor_factor_w_s"] == pytest.approx([cos_to_sensor(v) for v in y], abs=1e-14)
    assert f["sensor_factor_verified"] is True and f["bins"] == 10
    # through the command line into a tal HDF5 capture: the same, read back
    out = tmp_path / "cap.h5"
    assert main(["import-flatland", str(csv), "-o", str(out)]) == 0
    assert "configuration" in capsys.readouterr().out   # found Transient.json beside it
    back = read_capture(out)
    assert np.array_equal(back.H.view(np.uint32), cap.H.view(np.uint32))
    assert back.metadata["flatland"] == f and back.samples == 1000


def test_import_signal_in_refnlos_scale(tmp_path):
    """--scale refnlos: H = raw / (kappa · N · w_s), w_s = cos θ_s of each SPAD."""
    cfg = write_config(tmp_path, config(paths=2000))
    csv = write(tmp_path, "s.csv", signal_text())
    cap = read_transient_signal(csv, cfg, scale="refnlos", kappa=0.09)
    y = -0.5 + (np.arange(4) + 0.5) / 4
    w = np.array([cos_to_sensor(v) for v in y])
    want = expected_raw()[::-1].astype(np.float64) / (0.09 * 2000 * w[:, None])
    np.testing.assert_allclose(cap.H, want.astype(np.float32), rtol=1e-6, atol=0)
    assert cap.metadata["flatland"]["scale"] == "refnlos"
    assert cap.metadata["H_unit"].startswith("rad⁻¹ for 1 W of laser")


def test_import_confocal_signal_uses_flatlands_unnormalised_factor(tmp_path):
    """Confocal: the laser spots are the SPADs; h-conf-vert.txt weights by n · (x_s0 − x_s)
    without normalising: with the sensor at (0.3, −0.2) and n = (−1, 0) that is 0.9 for every
    SPAD."""
    cfg = write_config(tmp_path, config(method="Confocal", origin=(0.3, -0.2)))
    cap = read_transient_signal(write(tmp_path, "s.csv", signal_text()), cfg)
    assert cap.mode == "confocal" and np.allclose(cap.laser_points, cap.spad_points)
    assert tuple(cap.sensor_origin) == (0.3, -0.2)
    f = cap.metadata["flatland"]
    assert f["sensor_factor_w_s"] == pytest.approx([0.9] * 4, abs=1e-15)
    assert f["sensor_factor_verified"] is False


def test_import_signal_with_flatlands_texture_clamp(tmp_path):
    """Flatland clamps the bins to the GPU's largest texture (a power of two): 9.999 / 0.001
    = 9999 bins become 8192, each 9.999 / 8192 m wide."""
    cfg = write_config(tmp_path, config(n=2, dt=0.001, tmax=9.999))
    line = ",".join(["0"] * 8191 + ["1"])
    cap = read_transient_signal(write(tmp_path, "s.csv", signal_text([line, line])), cfg)
    assert cap.n_bins == 8192 and cap.delta_t_m == pytest.approx(9.999 / 8192, rel=1e-15)
    assert "texture_clamp" in cap.metadata["flatland"]


# -- import: reconstruction data ---------------------------------------------------------------------
RECON_LINES = ["1.5+2i,-0.5-1e-7i,3,0,2.5e-8+1.25e-8i,",
               "0.75,0+1i,-1-1i,4e-9,1,",
               "2,2,2,2,-2.5e+21-0.5i,"]


def test_import_reconstruction_built_by_the_rules(tmp_path):
    """5x3 phasor / confocal: complex values; line j is y = −1 + j (linspace(−1, 1, 3)),
    value i is x = −1.78 + 0.89 i; image = |a+bi| and phase = arg(a+bi) (float32)."""
    cfg = write_config(tmp_path, config())
    csv = write(tmp_path, "Transient.csv", "".join(ln + "\n" for ln in RECON_LINES))
    img = read_reconstruction(csv, cfg)
    z = np.array([[parse_value(t) for t in ln.split(",")[:-1]] for ln in RECON_LINES])
    assert img.image.shape == (3, 5) and img.image.dtype == np.float32
    assert np.array_equal(img.image, np.abs(z).astype(np.float32))
    assert np.array_equal(img.phase, np.angle(z).astype(np.float32))
    assert img.image[0, 0] == np.float32(2.5) and img.phase[2, 0] == 0.0
    assert img.x_m == pytest.approx([-1.78, -0.89, 0.0, 0.89, 1.78], abs=1e-15)
    assert img.y_m == pytest.approx([-1.0, 0.0, 1.0], abs=1e-15)
    p = img.params
    assert (img.camera, img.filter) == ("confocal", "phasor")
    assert p["wavelength_m"] == pytest.approx(0.06) and p["sigma_m"] == pytest.approx(0.03)
    assert p["extent"] == [-1.78, 1.78, -1.0, 1.0] and p["resolution"] == [5, 3]
    assert "linspace" in p["grid"] and p["value_unit"].startswith("Flatland raw")
    # through the command line into an .npz like `run` writes
    out = tmp_path / "img.npz"
    assert main(["import-flatland", str(csv), "-o", str(out)]) == 0
    back = load_image(out)
    assert np.array_equal(back.image, img.image) and np.array_equal(back.phase, img.phase)


def test_import_real_reconstruction_keeps_the_real_part(tmp_path):
    """A Laplacian image is real: Flatland displays the real part; an imaginary part (here
    2 in one value) is ignored and its size recorded."""
    cfg = write_config(tmp_path, config(filt={"type": "Laplacian"}, resolution="5x3"))
    lines = ["1+2i,-0.5,3,0,1,", "0,0,0,0,0,", "-1,-2,-3,-4,-5,"]
    img = read_reconstruction(write(tmp_path, "Transient.csv", "\n".join(lines) + "\n"), cfg)
    assert img.phase is None and img.filter == "laplacian"
    assert img.image[0].tolist() == [1.0, -0.5, 3.0, 0.0, 1.0]
    assert img.image[2].tolist() == [-1.0, -2.0, -3.0, -4.0, -5.0]
    assert img.params["imag_part_ignored_max_abs"] == 2.0


# -- real Flatland configurations -------------------------------------------------------------------
@pytest.mark.parametrize("rel", ["fig6/Non-confocal setup.json", "fig6/Confocal setup.json",
                                 "fig4/Laplacian.json"])
def test_signal_for_the_papers_configurations(tmp_path, rel):
    """A signal file of the shape Flatland writes for the paper's configurations (value
    10000·r + k at line r, bin k): the imported SPADs are refnlos's own for that JSON (the
    points a refnlos render of it uses), in reverse line order."""
    from refnlos import api
    from refnlos.transport.scene_data import laser_spots

    path = SHARED / "article_scenes" / rel
    if not path.is_file():
        pytest.skip(f"{path} not available")
    sc = api.load_scene(path)
    data = json.loads(path.read_text(encoding="utf-8-sig"))
    S = data["capture"]["num_spads"]
    T = int(data["capture"]["max_time"] / data["capture"]["delta_t"] + 0.05)
    text = "".join(",".join(str(10000 * r + k) for k in range(T)) + "\n" for r in range(S))
    cap = read_transient_signal(write(tmp_path, "Transient_signal.csv", text), path)
    assert cap.H.shape == (S, T) and cap.mode == sc.capture.mode
    assert np.array_equal(cap.spad_points, np.asarray(sc.spads.positions()))
    assert np.allclose(cap.laser_points, laser_spots(sc, sc.capture.mode), atol=1e-12)
    r = np.arange(S)[::-1][:, None]
    assert np.array_equal(cap.H, (10000 * r + np.arange(T)[None, :]).astype(np.float32))
    assert cap.samples == sc.capture.samples and cap.delta_t_m == data["capture"]["delta_t"]


DOWNLOADS = sorted(SHARED.rglob("Transient*.csv")) if SHARED.is_dir() else []


@pytest.mark.skipif(not DOWNLOADS, reason="no Flatland download files under shared/data/flatland")
@pytest.mark.parametrize("path", DOWNLOADS, ids=lambda p: p.name)
def test_real_flatland_downloads(path):
    """Flatland's own downloads (when the shared data holds any) import with their JSON."""
    from refnlos.io.flatland_files import find_config

    cfg = find_config(path)
    if cfg is None:
        pytest.skip(f"no configuration beside {path}")
    if path.stem.lower().startswith("transient_signal"):
        cap = read_transient_signal(path, cfg)
        assert np.all(np.isfinite(cap.H)) and np.all(cap.H >= 0)
    else:
        img = read_reconstruction(path, cfg)
        assert np.all(np.isfinite(img.image))


# -- bad input ------------------------------------------------------------------------------------
@pytest.mark.parametrize("lines, needles", [
    (SIGNAL_LINES[:3], ["has 3 lines", "capture.num_spads is 4", "--config"]),
    ([ln + ",0" for ln in SIGNAL_LINES], ["line 1", "has 11 values", "= 10 bins", "--config"]),
    (SIGNAL_LINES[:1] + ["1,2,3"] + SIGNAL_LINES[2:], ["line 2", "has 3 values, line 1 has 10"]),
    (SIGNAL_LINES[:2] + ["1,2,3,1.2.3,5,6,7,8,9,10"] + SIGNAL_LINES[3:],
     ["line 3, value 4", "'1.2.3' is not a number"]),
    (SIGNAL_LINES[:2] + ["1,2,3,1+2i,5,6,7,8,9,10"] + SIGNAL_LINES[3:],
     ["line 3, value 4", "is complex", "--kind reconstruction"]),
    ([ln + "," for ln in SIGNAL_LINES], ["line 1", "ends with a comma", "--kind reconstruction"]),
    (SIGNAL_LINES[:3] + ["0,0,NaN,0,0,0,0,0,0,0"], ["line 4, value 3", "NaN or infinite"]),
    (SIGNAL_LINES[:1] + [""] + SIGNAL_LINES[1:3], ["line 2", "empty line"]),
])
def test_bad_signal_files_fail_with_one_line(tmp_path, capsys, lines, needles):
    write_config(tmp_path, config())
    csv = write(tmp_path, "Transient_signal.csv", signal_text(lines))
    one_line_error(capsys, ["import-flatland", csv, "-o", tmp_path / "c.h5"], str(csv),
                   *needles)
    assert not (tmp_path / "c.h5").exists()


def test_bad_configuration_and_missing_files(tmp_path, capsys):
    csv = write(tmp_path, "Transient_signal.csv", signal_text())
    one_line_error(capsys, ["import-flatland", csv, "-o", tmp_path / "c.h5"],
                   "no configuration (.json) found beside it", "--config")
    bad = config()
    del bad["capture"]["num_spads"]
    cfg = write_config(tmp_path, bad, "bad.json")
    one_line_error(capsys, ["import-flatland", csv, "--config", cfg, "-o", tmp_path / "c.h5"],
                   "capture.num_spads")
    write(tmp_path, "empty.csv", "\n\n")
    one_line_error(capsys, ["import-flatland", tmp_path / "empty.csv", "--config", cfg, "-o",
                            tmp_path / "c.h5"], "is empty")
    write_config(tmp_path, config())
    one_line_error(capsys, ["import-flatland", csv, "-o", tmp_path / "c.png"], "-o")
    rec = write(tmp_path, "Transient.csv", "1,2,\n")
    one_line_error(capsys, ["import-flatland", rec, "-o", tmp_path / "i.npz"],
                   "has 1 lines", "reconstruction.resolution is 5x3")


# -- export ----------------------------------------------------------------------------------------------
def flatland_capture(mode="single", t_start_bins=2, samples=500, metadata=None, x=1.2,
                     t_start_m=None) -> Capture:
    """4 SPADs at Flatland's cells of [−0.5, 0.5] (refnlos order), sensor (0.1, −0.55)."""
    rng = np.random.default_rng(7)
    y = -0.5 + (np.arange(4) + 0.5) / 4
    sp = np.stack([np.full(4, x), y], axis=1)
    lp = sp.copy() if mode == "confocal" else np.array([[1.2, 0.0]])
    shape = (3, 4, 12) if mode == "exhaustive" else (4, 12)
    if mode == "exhaustive":
        lp = sp[:3]
    H = (rng.random(shape) * 1e-3).astype(np.float32)
    H[..., :3] = 0
    return Capture(H=H, mode=mode, spad_points=sp, spad_normals=np.tile([-1.0, 0.0], (4, 1)),
                   laser_points=lp, laser_normals=np.tile([-1.0, 0.0], (len(lp), 1)),
                   laser_origin=(0.0, -0.6), sensor_origin=(0.1, -0.55), delta_t_m=0.003,
                   t_start_m=t_start_bins * 0.003 if t_start_m is None else t_start_m,
                   samples=samples,
                   metadata=metadata if metadata is not None else {"bounce_min": 3,
                                                                    "bounce_max": 5})


def read_signal_csv(path: Path) -> np.ndarray:
    text = path.read_text(encoding="utf-8")
    assert text.endswith("\n") and not any(ln.endswith(",") for ln in text.splitlines())
    return np.array([[float(t) for t in ln.split(",")] for ln in text.splitlines()])


def test_export_signal_follows_the_rules(tmp_path, capsys):
    """Default --scale flatland: line r is the SPAD with the r-th largest y, the two bins
    before t_start = 2·0.003 are zeros, then kappa·N·w_s·H as float32 (N = 500, w_s =
    cos θ_s toward (0.1, −0.55)); Transient.json describes the capture; refnlos_export.json
    states the relation."""
    from refnlos.scene.flatland_json import load_flatland_json

    cap = flatland_capture()
    src = tmp_path / "cap.h5"
    from refnlos.io.hdf5 import write_capture

    write_capture(src, cap)
    out = tmp_path / "fl"
    assert main(["export-flatland", str(src), "-o", str(out)]) == 0
    capsys.readouterr()
    vals = read_signal_csv(out / "Transient_signal.csv")
    assert vals.shape == (4, 14) and np.all(vals[:, :2] == 0)
    y = cap.spad_points[:, 1]
    w = np.array([cos_to_sensor(v, (0.1, -0.55)) for v in y])
    want = (KAPPA_NOMINAL * 500 * w[:, None] * cap.H.astype(np.float64))[::-1]
    np.testing.assert_allclose(vals[:, 2:], want.astype(np.float32), rtol=2e-7, atol=0)
    # every number reads back to a float32 exactly (Flatland's texture values)
    assert np.array_equal(vals.astype(np.float32).astype(np.float64), vals)
    text = (out / "Transient_signal.csv").read_text()
    assert "e-0" not in text and "e+0" not in text      # JavaScript's exponents: 1e-7
    data = json.loads((out / "Transient.json").read_text(encoding="utf-8"))
    c = data["capture"]
    assert c == {"method": "Non-confocal", "origin": [0.1, -0.55], "num_spads": 4,
                 "spad_boundaries": [-0.5, 0.5], "delta_t": 0.003,
                 "max_time": pytest.approx(14 * 0.003), "bounces_saved": [3, 5],
                 "sample_count": "500 light paths"}
    assert data["light_source"] == {"spread": "Laser", "origin": [0.0, -0.6],
                                    "look_at": [1.2, 0.0]}
    side = json.loads((out / "refnlos_export.json").read_text(encoding="utf-8"))
    ts = side["transient_signal"]
    assert ts["scale"] == "flatland" and ts["t_start_padding_bins"] == 2
    assert ts["sensor_factor_w_s"] == pytest.approx(w.tolist(), abs=1e-14)
    assert side["relation"] == "H_flatland[s, n] ≈ kappa · N · w_s · H_refnlos[s, n]"
    assert any("not one of Flatland's scenes" in n for n in side["notes"])
    # the scene is not Flatland's: refnlos still reads the configuration's capture
    cfg = out / "Transient.json"
    with pytest.raises(Exception):
        load_flatland_json(cfg)
    back = read_transient_signal(out / "Transient_signal.csv", cfg, scale="refnlos")
    assert "scene_geometry" in back.metadata
    np.testing.assert_allclose(back.H[:, 2:], cap.H, rtol=1e-6, atol=1e-12)
    assert np.array_equal(back.spad_points, cap.spad_points)
    assert tuple(back.sensor_origin) == (0.1, -0.55)


def test_export_refnlos_scale_round_trips_bit_for_bit(tmp_path):
    """--scale refnlos writes H as is; importing with the default (raw) scale gives H back
    bit for bit (float32 printed as JavaScript prints it reads back exactly)."""
    from refnlos.io.flatland_files import config_for, write_transient_signal

    cfg_data = config(n=4, tmax=14 * 0.003, paths=500)
    cap = flatland_capture(metadata={"bounce_min": 3, "bounce_max": 11,
                                     "scene_text": json.dumps(cfg_data),
                                     "scene_format": "flatland-json"})
    cap.H[0, 5] = np.float32(3.4028234663852886e+38)
    cap.H[1, 6] = np.float32(1.401298464324817e-45)
    write_transient_signal(tmp_path / "Transient_signal.csv", cap, scale="refnlos")
    data, notes = config_for(cap)
    assert data["scene"] == {"name": "Line"} and not notes   # the embedded Flatland scene
    (tmp_path / "Transient.json").write_text(json.dumps(data), encoding="utf-8")
    back = read_transient_signal(tmp_path / "Transient_signal.csv", tmp_path / "Transient.json")
    assert np.array_equal(back.H[:, 2:].view(np.uint32), cap.H.view(np.uint32))
    assert np.array_equal(back.laser_points, [[1.2, -0.6 + 0.6 * 1.2 / LOOK_AT[0]]]) or \
        back.laser_points == pytest.approx([[1.2, -0.6 + 0.6 * 1.2 / LOOK_AT[0]]], abs=1e-12)


def test_export_reconstruction_follows_the_rules(tmp_path):
    """Transient.csv: line j = image row j (y up), every value followed by a comma, complex
    a+bi / a-bi for a phasor image (|I|·exp(iφ)), a plain a when b = 0."""
    from refnlos.io.flatland_files import write_reconstruction

    x = np.linspace(-1.78, 1.78, 5)
    y = np.linspace(-1.0, 1.0, 3)
    mag = np.array([[1, 2, 0, 4, 5], [0.5, 0, 1e-7, 2, 3], [1, 1, 1, 1, 1]], np.float32)
    ph = np.array([[0, np.pi / 2, 0, -np.pi / 2, 1.0], [0.3, 0, 0, 2.0, -3.0], [0] * 5],
                  np.float32)
    img = ImageData(image=mag, phase=ph, x_m=x, y_m=y, camera="confocal", filter="phasor",
                    params={"wavelength_m": 0.06, "sigma_m": 0.03, "gate_time_m": 0.0})
    write_reconstruction(tmp_path / "Transient.csv", img)
    lines = (tmp_path / "Transient.csv").read_text().split("\n")
    assert lines[-1] == "" and all(ln.endswith(",") for ln in lines[:-1]) and len(lines) == 4
    toks = [ln.split(",")[:-1] for ln in lines[:-1]]
    assert toks[0][0] == "1" and toks[2] == ["1"] * 5        # b = 0: a alone
    z = mag.astype(np.float64) * np.exp(1j * ph.astype(np.float64))
    got = np.array([[parse_value(t) for t in row] for row in toks])
    np.testing.assert_allclose(got.real, z.real.astype(np.float32), rtol=0, atol=0)
    np.testing.assert_allclose(got.imag, z.imag.astype(np.float32), rtol=0, atol=0)
    assert "-" in toks[0][3] and toks[0][3].endswith("i")   # a-bi
    # and back through the reader (with a configuration of this size)
    write_config(tmp_path, config())
    back = read_reconstruction(tmp_path / "Transient.csv", tmp_path / "Transient.json")
    np.testing.assert_allclose(back.image, mag, rtol=1e-6, atol=1e-12)
    # a Laplacian image is real: a alone, signed
    lap = ImageData(image=-mag, x_m=x, y_m=y, camera="confocal", filter="laplacian")
    write_reconstruction(tmp_path / "L.csv", lap)
    assert (tmp_path / "L.csv").read_text().split("\n")[0] == "-1,-2,0,-4,-5,"


def test_export_capture_and_image_together(tmp_path, capsys):
    """A capture rendered from a Flatland JSON (its scene embedded) and its image: the three
    files; Transient.json loads in refnlos's Flatland loader with the capture's settings."""
    from refnlos.scene.flatland_json import load_flatland_json

    cfg_data = config(n=4, tmax=14 * 0.003, paths=500, resolution="5x3")
    cap = flatland_capture(metadata={"bounce_min": 3, "bounce_max": 11,
                                     "scene_text": json.dumps(cfg_data),
                                     "scene_format": "flatland-json"})
    from refnlos.io.hdf5 import write_capture

    write_capture(tmp_path / "cap.h5", cap)
    img = ImageData(image=np.ones((3, 5), np.float32), x_m=np.linspace(-1.78, 1.78, 5),
                    y_m=np.linspace(-1, 1, 3), camera="time-gated", filter="none",
                    params={"gate_time_m": 0.006})
    save_image(tmp_path / "img.npz", img)
    out = tmp_path / "fl"
    assert main(["export-flatland", str(tmp_path / "cap.h5"), str(tmp_path / "img.npz"),
                 "-o", str(out)]) == 0
    stdout = capsys.readouterr().out
    for name in ("Transient_signal.csv", "Transient.csv", "Transient.json",
                 "refnlos_export.json"):
        assert f"wrote {out / name}" in stdout
    sc = load_flatland_json(out / "Transient.json")
    assert sc.name == "Line" and sc.spads.n_spads == 4 and sc.capture.n_bins == 14
    assert sc.reconstruction.camera == "time-gated" and sc.reconstruction.filter == "none"
    assert sc.reconstruction.gate_time_m == pytest.approx(0.006)
    assert sc.reconstruction.resolution == (5, 3)
    assert sc.capture.samples == 500 and sc.sensor.origin == (0.1, -0.55)


@pytest.mark.parametrize("kw, needles", [
    (dict(mode="exhaustive"), ["exhaustive", "single_laser"]),
    (dict(x=1.0), ["x = 1.2"]),
    (dict(t_start_m=0.001), ["t_start", "multiple of delta_t_m"]),
    (dict(samples=0), ["samples = 0", "--paths"]),
    (dict(metadata={}), ["bounce", "--bounces"]),
])
def test_export_refuses_what_flatland_cannot_hold(tmp_path, capsys, kw, needles):
    from refnlos.io.hdf5 import write_capture

    write_capture(tmp_path / "cap.h5", flatland_capture(**kw))
    one_line_error(capsys, ["export-flatland", tmp_path / "cap.h5", "-o", tmp_path / "fl"],
                   str(tmp_path / "cap.h5"), *needles)
    assert not (tmp_path / "fl" / "Transient_signal.csv").exists()


def test_errors_are_value_errors_naming_the_file(tmp_path):
    write_config(tmp_path, config())
    csv = write(tmp_path, "Transient_signal.csv", signal_text(SIGNAL_LINES[:2]))
    with pytest.raises(FlatlandFileError, match=r"Transient_signal\.csv: has 2 lines"):
        read_transient_signal(csv, tmp_path / "Transient.json")
    assert issubclass(FlatlandFileError, ValueError)
