"""tal interoperability of refnlos's HDF5 captures (needs the optional y-tal package)."""
from __future__ import annotations

import numpy as np
import pytest

from refnlos.io.hdf5 import CaptureFileWarning, read_capture, write_capture

from _io_captures import LASER_ORIGIN, SENSOR_ORIGIN, build_capture

MODES = ("single", "confocal", "exhaustive")

tal_io = pytest.importorskip("tal.io", reason="tal (y-tal) is an optional validation extra")


@pytest.mark.parametrize("mode", MODES)
def test_tal_reads_refnlos_file(tmp_path, make_capture, mode):
    cap = make_capture(mode, first_and_last=(mode == "single"))
    path = tmp_path / "c.h5"
    write_capture(path, cap, scene_text="x = 1", scene_format="refnlos-toml")
    data = tal_io.read_capture(str(path))
    from tal.enums import GridFormat, HFormat

    if mode == "exhaustive":
        assert data.H_format == HFormat.T_Li_Si
        assert np.array_equal(data.H, np.moveaxis(cap.H, -1, 0))
    else:
        assert data.H_format == HFormat.T_Si
        assert np.array_equal(data.H, cap.H.T)
    assert data.sensor_grid_format == GridFormat.N_3 == data.laser_grid_format
    assert float(data.delta_t) == cap.delta_t_m and float(data.t_start) == cap.t_start_m
    assert bool(data.t_accounts_first_and_last_bounces) is cap.first_and_last
    assert np.array_equal(data.laser_xyz, [*LASER_ORIGIN, 0.0])
    assert np.array_equal(data.sensor_xyz, [*SENSOR_ORIGIN, 0.0])
    assert data.is_confocal() is (mode == "confocal")
    # the YAML scene_info parsed by tal (PyYAML) carries refnlos's metadata unchanged
    info = data.scene_info
    assert info["original_format"] == "refnlos" and info["refnlos"]["mode"] == mode
    assert info["refnlos"]["metadata"]["scene_text"] == "x = 1"
    assert info["refnlos"]["metadata"]["tiny"] == 1e-5  # a float for YAML too, not '1e-05'


def _point_target_capture(mode: str, target, t_start_m: float, first_and_last: bool):
    """H = 1 in the bin of the exact third-bounce time of a point reflector at ``target``,
    for every (laser spot, SPAD) pair, 0 elsewhere."""
    dt, n_bins = 0.003, 1500
    ref = build_capture(mode, n_spads=7, n_lasers=3, n_bins=n_bins, t_start_m=t_start_m,
                        delta_t_m=dt, first_and_last=first_and_last, H=None)
    x_v = np.asarray(target)
    lp, sp = ref.laser_points, ref.spad_points
    pairs = [(i, i) for i in range(len(sp))] if mode == "confocal" else \
        [(l, s) for l in range(len(lp)) for s in range(len(sp))]
    H = np.zeros((len(lp), len(sp), n_bins) if mode == "exhaustive" else (len(sp), n_bins),
                 np.float32)
    fracs = []
    for l, s in pairs:
        t = np.linalg.norm(lp[l] - x_v) + np.linalg.norm(x_v - sp[s])
        if first_and_last:
            t += (np.linalg.norm(lp[l] - ref.laser_origin)
                  + np.linalg.norm(sp[s] - ref.sensor_origin))
        u = (t - t_start_m) / dt
        fracs.append(u - np.floor(u))
        idx = (l, s, int(u)) if mode == "exhaustive" else (s, int(u))
        H[idx] = 1.0
    # tal computes the bin in float32: stay clear of bin edges so both agree on the bin
    assert 1e-3 < min(fracs) and max(fracs) < 1 - 1e-3
    return ref.replace(H=H), len(pairs)


@pytest.mark.parametrize("mode,first_and_last", [("single", True), ("confocal", True),
                                                 ("exhaustive", False)])
def test_tal_backprojection_focuses_a_point_target(tmp_path, mode, first_and_last):
    """tal.reconstruct.bp on a refnlos file: every ellipse passes through the target, so the
    backprojection there equals the number of (laser, SPAD) pairs, and is lower elsewhere.
    A wrong axis order, t_start or device convention would break the count."""
    from tal.enums import CameraSystem
    import tal.reconstruct

    target = (0.55, 0.12)
    cap, n_pairs = _point_target_capture(mode, target, t_start_m=0.3,
                                         first_and_last=first_and_last)
    path = tmp_path / "pt.h5"
    write_capture(path, cap)
    data = tal_io.read_capture(str(path))
    xs = target[0] + np.array([0.0, -0.12, 0.12, 0.0, 0.0, 0.05])
    ys = target[1] + np.array([0.0, 0.0, 0.0, -0.15, 0.15, 0.05])
    volume = np.stack([xs, ys, np.zeros_like(xs)], axis=1)
    image = tal.reconstruct.bp.solve(data, volume_xyz=volume,
                                     camera_system=CameraSystem.DIRECT_LIGHT, progress=False)
    assert image.shape == (len(xs),)
    assert image[0] == n_pairs
    assert np.all(image[1:] < n_pairs)


def _tal_capture(H, H_format, sensor_grid, laser_grid, sensor_normals, laser_normals, fmt,
                 sensor_xyz=(0.0, -0.6, 0.0), laser_xyz=(0.0, -0.6, 0.0)):
    from tal.enums import GridFormat, HFormat
    from tal.io.capture_data import NLOSCaptureData

    d = NLOSCaptureData()
    d.H = H.astype(np.float32)
    d.H_format = HFormat[H_format]
    d.sensor_xyz = np.array(sensor_xyz, np.float32)
    d.laser_xyz = np.array(laser_xyz, np.float32)
    d.sensor_grid_xyz, d.laser_grid_xyz = sensor_grid, laser_grid
    d.sensor_grid_normals, d.laser_grid_normals = sensor_normals, laser_normals
    d.sensor_grid_format = d.laser_grid_format = GridFormat[fmt]
    d.delta_t, d.t_start, d.t_accounts_first_and_last_bounces = 0.01, 0.5, True
    d.scene_info = {"tal_version": "0.20.0", "config": {"bin_width_opl": 0.01}}
    return d


def _xy3(nx, ny, x0, z=0.0, nrm=(-1.0, 0.0, 0.0)):
    g = np.zeros((nx, ny, 3), np.float32)
    g[..., 0] = x0
    g[..., 1] = np.linspace(-0.5, 0.5, nx * ny).reshape(nx, ny)
    g[..., 2] = z
    n = np.broadcast_to(np.array(nrm, np.float32), (nx, ny, 3)).copy()
    return g, n


def test_refnlos_reads_tal_written_grid_file(tmp_path):
    """A T_Sx_Sy file written by tal itself: flattened in C order (tal's convert_to_N_3)."""
    rng = np.random.default_rng(3)
    sg, sn = _xy3(3, 2, 1.2)
    lg, ln = np.array([[[1.2, 0.0, 0.0]]], np.float32), np.array([[[-1.0, 0, 0]]], np.float32)
    H = rng.random((40, 3, 2)).astype(np.float32)
    path = tmp_path / "tal.hdf5"
    tal_io.write_capture(str(path), _tal_capture(H, "T_Sx_Sy", sg, lg, sn, ln, "X_Y_3"))
    cap = read_capture(path)
    assert cap.mode == "single" and cap.H.shape == (6, 40)
    assert np.array_equal(cap.H[2 * 1 + 1], H[:, 1, 1])  # s = sx·Sy + sy
    assert np.allclose(cap.spad_points, sg.reshape(-1, 3)[:, :2])
    assert np.allclose(cap.spad_normals, [[-1.0, 0.0]] * 6)
    assert cap.delta_t_m == pytest.approx(0.01) and cap.t_start_m == pytest.approx(0.5)
    assert cap.metadata["source_format"] == "tal"
    assert cap.metadata["scene_info"]["config"]["bin_width_opl"] == 0.01


def test_refnlos_reads_tal_exhaustive_grid_and_confocal(tmp_path):
    rng = np.random.default_rng(4)
    sg, sn = _xy3(2, 2, 1.2)
    lg, ln = _xy3(3, 1, 1.2)
    H = rng.random((30, 3, 1, 2, 2)).astype(np.float32)
    tal_io.write_capture(str(tmp_path / "e.h5"),
                         _tal_capture(H, "T_Lx_Ly_Sx_Sy", sg, lg, sn, ln, "X_Y_3"))
    cap = read_capture(tmp_path / "e.h5")
    assert cap.mode == "exhaustive" and cap.H.shape == (3, 4, 30)
    assert np.array_equal(cap.H[2, 3], H[:, 2, 0, 1, 1])
    # confocal: laser grid = sensor grid
    Hc = rng.random((30, 2, 2)).astype(np.float32)
    tal_io.write_capture(str(tmp_path / "c.h5"), _tal_capture(Hc, "T_Sx_Sy", sg, sg, sn, sn,
                                                               "X_Y_3"))
    cc = read_capture(tmp_path / "c.h5")
    assert cc.mode == "confocal" and np.array_equal(cc.laser_points, cc.spad_points)


def test_nonzero_z_is_projected_with_a_warning(tmp_path):
    sg, sn = _xy3(4, 1, 1.2, z=0.3, nrm=(0.0, 0.0, 1.0))  # a 3-D wall in the z = 0.3 plane
    lg, ln = sg[:1, :1].copy(), sn[:1, :1].copy()
    H = np.ones((10, 4, 1), np.float32)
    tal_io.write_capture(str(tmp_path / "z.h5"), _tal_capture(H, "T_Sx_Sy", sg, lg, sn, ln, "X_Y_3",
                                                               sensor_xyz=(0, 0, 1.0)))
    with pytest.warns(CaptureFileWarning) as rec:
        cap = read_capture(tmp_path / "z.h5")
    text = " ".join(str(w.message) for w in rec)
    assert "sensor_grid_xyz" in text and "sensor_xyz" in text and "perpendicular" in text
    assert np.allclose(cap.spad_points, sg.reshape(-1, 3)[:, :2])
    assert np.all(cap.spad_normals == 0.0)


