"""Imaging speed: refnlos.imaging.reconstruct versus tal on the same H and voxel grid, and
refnlos reconstructions/s at Flatland's sizes.

- **BP**: refnlos ``camera="confocal", filter="none", interpolation="nearest"`` versus
  ``tal.reconstruct.bp.solve(camera_system=DIRECT_LIGHT)`` (the same sum, REFERENCE §5; agreement
  is recorded).
- **Phasor BP**: refnlos ``filter="phasor"`` (λ = σ = 3 cm) versus tal's
  ``filter_H(filter_name="pf")`` followed by ``bp.solve``.
- **pf_dev**: tal's phasor-field solver (``nt=``, ``compensate_invsq=False``) on a small grid.
  tal 0.20's pf_dev fails when the capture accounts for the first and last bounces (it tests an
  array with ``np.isclose(...)`` in ``fft_and_compensate_014``), so it runs on a copy with
  ``t_accounts_first_and_last_bounces = False`` (same work, different delays: timing only).
- **Flatland sizes**: a confocal capture of 64 SPADs × 3333 bins, confocal camera + phasor
  filter at 256×144 and 910×512 (targets ≥ 50/s and ≥ 5/s), with the phasor filter timed alone.
All times are medians over the rounds, each tool after one untimed warm-up call on the same
grid (Dr.Jit kernel compilation for refnlos; imports, caches and allocations for tal).
"""

import os
import time

import numpy as np
import pytest

import refnlos
from _common import (REPEATS, median, run_bench, scene, shrink, size, spread, timed,
                     with_spads)

EXTENT = (-1.78, 1.78, -1.0, 1.0)
TAL_GRIDS = [size((256, 144), (16, 9)), size((910, 512), (32, 18))]
PFDEV_GRID = size((64, 36), (8, 5))
FLATLAND_GRIDS = [size((256, 144), (16, 9)), size((910, 512), (32, 18))]
IMG_ROUNDS = size(max(REPEATS, 7), 1)

_CAPS = {}


def _capture(mode):
    if mode not in _CAPS:
        sc = scene("line")
        sc = shrink(sc)
        n = size(20_000, 500) if mode == "single" else size(2_000, 20)
        _CAPS[mode] = refnlos.render(sc, samples=n, mode=mode, estimator="connect", threads=2,
                                     seed=3)
    return _CAPS[mode]


ROW_SPADS = size(128, 8)
ROW_LASERS = size(int(os.environ.get("REFNLOS_BENCH_EXHAUSTIVE_LASERS", "16")), 2)


def _row_captures():
    """(single, exhaustive) captures of the same ROW_SPADS SPADs (Line scene); the exhaustive
    one keeps the first ROW_LASERS laser spots of a ROW_SPADS × ROW_SPADS render."""
    if "rows" not in _CAPS:
        sc = shrink(with_spads(scene("line"), ROW_SPADS), ROW_SPADS)
        single = refnlos.render(sc, samples=size(20_000, 500), mode="single",
                                estimator="connect", threads=2, seed=3)
        ex = refnlos.render(sc, samples=size(100, 20), mode="exhaustive", estimator="connect",
                            threads=2, seed=3)
        ex = ex.replace(H=np.ascontiguousarray(ex.H[:ROW_LASERS]),
                        laser_points=ex.laser_points[:ROW_LASERS],
                        laser_normals=ex.laser_normals[:ROW_LASERS])
        _CAPS["rows"] = (single, ex)
    return _CAPS["rows"]


# -- the yardstick: linearly interpolated random gathers over H ----------------------------------
def _yardstick_body(T, Hre, Him, n_rows, n_bins, n_lanes, span):
    """|Σ_r H(r, u_r)| with u_r a hashed position in [0, n_bins − 1) per (lane, row): four
    scalar gathers and two lerps per lane and row, like a plain backprojection's sampling."""
    dr, Float, UInt32 = T.dr, T.Float, T.UInt32
    idx = dr.arange(UInt32, n_lanes)
    acc_re = Float(0)
    acc_im = Float(0)
    r = UInt32(0)
    while r < n_rows:
        h = idx * 0x9E3779B1 + r * 0x85EBCA77
        h ^= h >> 15
        h *= 0x2C1B3C6D
        h ^= h >> 12
        u = Float(h >> 8) * span
        uf = dr.floor(u)
        w = u - uf
        i0 = r * n_bins + UInt32(uf)
        i1 = i0 + 1
        acc_re += dr.fma(w, dr.gather(Float, Hre, i1) - dr.gather(Float, Hre, i0),
                         dr.gather(Float, Hre, i0))
        acc_im += dr.fma(w, dr.gather(Float, Him, i1) - dr.gather(Float, Him, i0),
                         dr.gather(Float, Him, i0))
        r += 1
    return dr.sqrt(acc_re * acc_re + acc_im * acc_im)


_YARDSTICK = {}


def yardstick(Hf, n_lanes):
    """Run the yardstick kernel over the complex (n_rows, n_bins) ``Hf`` with ``n_lanes`` lanes
    (compiled once, every size opaque); returns the evaluated result as NumPy."""
    from refnlos.runtime.backend import types
    T = types(None)
    dr = T.dr
    if "k" not in _YARDSTICK:
        _YARDSTICK["k"] = dr.syntax(_yardstick_body)
    n_rows, n_bins = Hf.shape
    F, U = T.Float, T.UInt32
    re = F(np.ascontiguousarray(Hf.real, dtype=np.float32).ravel())
    im = F(np.ascontiguousarray(Hf.imag, dtype=np.float32).ravel())
    out = _YARDSTICK["k"](T, re, im, dr.opaque(U, n_rows), dr.opaque(U, n_bins), int(n_lanes),
                          dr.opaque(F, (n_bins - 1.001) / 2.0 ** 24))
    dr.eval(out)
    return out.numpy()


def _interleaved(fns, rounds):
    """Time each function of ``fns`` once per round, alternating (shared-machine noise hits
    all of them alike); returns one list of wall seconds per function."""
    out = [[] for _ in fns]
    for _ in range(rounds):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            out[k].append(time.perf_counter() - t0)
    return out


def test_backprojection_vs_yardstick(record):
    from refnlos.imaging import filters
    from refnlos.imaging.backprojection import backproject, capture_rows
    from refnlos.imaging.reconstruction import voxel_grid
    cap = _capture("confocal")
    res = FLATLAND_GRIDS[-1]
    x_m, y_m = voxel_grid(res, EXTENT)
    Hf = filters.phasor_filter(cap.H, cap.delta_t_m, 0.03, 0.03)
    rows = capture_rows(cap, Hf)
    n_rows, nvox = Hf.shape[0], res[0] * res[1]

    def bp():
        return backproject(rows, x_m, y_m, delta_t_m=cap.delta_t_m, t_start_m=cap.t_start_m,
                           camera="confocal")

    def full():
        return refnlos.reconstruct(cap, camera="confocal", filter="phasor", wavelength_m=0.03,
                                   sigma_m=0.03, resolution=res, extent=EXTENT)
    bp(), full(), yardstick(Hf, nvox)                # compile all three
    t_bp, t_full, t_y = _interleaved([bp, full, lambda: yardstick(Hf, nvox)], IMG_ROUNDS)
    per = 1e9 / (n_rows * nvox)
    ratios = [a / b for a, b in zip(t_bp, t_y)]
    record.update(kind="imaging_yardstick", resolution=list(res), voxels=nvox, rows=n_rows,
                  n_bins=Hf.shape[1], runs=IMG_ROUNDS,
                  backprojection_ns_per_voxel_row=median(t_bp) * per,
                  yardstick_ns_per_voxel_row=median(t_y) * per,
                  reconstruct_ns_per_voxel_row=median(t_full) * per,
                  ratio=median(ratios), ratio_spread=spread(ratios),
                  backprojection_runs=t_bp, yardstick_runs=t_y, reconstruct_runs=t_full,
                  reconstructions_per_s=1.0 / median(t_full), target_ratio=1.0)
    assert np.isfinite(median(ratios))


def test_exhaustive_vs_single_per_row(record):
    single, ex = _row_captures()
    res = FLATLAND_GRIDS[-1]
    kw = dict(camera="confocal", filter="phasor", wavelength_m=0.03, sigma_m=0.03,
              resolution=res, extent=EXTENT)
    n_single = single.H.shape[0]
    n_ex = ex.H.shape[0] * ex.H.shape[1]
    fs = lambda: refnlos.reconstruct(single, **kw)     # noqa: E731
    fe = lambda: refnlos.reconstruct(ex, **kw)         # noqa: E731
    fs(), fe()
    rounds = size(max(REPEATS, 7), 1)    # single: ~80 ms a call, so its median is noisy
    t_s, t_e = _interleaved([fs, fe], rounds)
    nvox = res[0] * res[1]
    ps = [t / (n_single * nvox) * 1e9 for t in t_s]
    pe = [t / (n_ex * nvox) * 1e9 for t in t_e]
    ratios = [b / a for a, b in zip(ps, pe)]
    record.update(kind="imaging_rows", resolution=list(res), voxels=nvox,
                  n_spads=int(n_single), n_lasers=int(ex.H.shape[0]), exhaustive_rows=int(n_ex),
                  n_bins=int(single.H.shape[-1]), runs=rounds,
                  single_s=median(t_s), exhaustive_s=median(t_e),
                  single_ns_per_voxel_row=median(ps), exhaustive_ns_per_voxel_row=median(pe),
                  ratio=median(ratios), ratio_spread=spread(ratios),
                  exhaustive_128x128_estimate_s=median(pe) * 1e-9 * nvox * 128 * 128,
                  single_runs=t_s, exhaustive_runs=t_e, target_ratio=1.0)
    assert np.isfinite(median(ratios))


def _tal_data(cap, first_and_last=None):
    from validation.tal_interop import tal_capture_data

    return tal_capture_data(cap, first_and_last)


def _volume(rec):
    X, Y = np.meshgrid(rec.x_m, rec.y_m, indexing="xy")
    return np.stack([X, Y, np.zeros_like(X)], -1).astype(np.float32)


def _quiet_tal():
    import logging
    try:
        from tal.log import LogLevel, set_log_level   # noqa: F401
        set_log_level(LogLevel.WARNING)
    except Exception:
        logging.getLogger("tal").setLevel(logging.WARNING)


@pytest.mark.parametrize("res", TAL_GRIDS, ids=lambda r: f"{r[0]}x{r[1]}")
def test_refnlos_vs_tal(record, res):
    tal = pytest.importorskip("tal")
    import tal.reconstruct.bp as bp
    from tal.enums import CameraSystem, VolumeFormat
    _quiet_tal()
    cap = _capture("single")
    kw = dict(camera="confocal", resolution=res, extent=EXTENT)
    # --- BP, no filter
    t_r, rec = timed(lambda: refnlos.reconstruct(cap, filter="none", interpolation="nearest", **kw),
                     repeats=IMG_ROUNDS, warmup=1)
    vol = _volume(rec).reshape(-1, 3)
    data = _tal_data(cap)
    tal_rounds = max(1, min(IMG_ROUNDS, 3))
    t_t, out = timed(lambda: bp.solve(data, vol, volume_format=VolumeFormat.N_3,
                                      camera_system=CameraSystem.DIRECT_LIGHT, progress=False),
                     repeats=tal_rounds, warmup=1)   # warmed up like refnlos
    img_t = np.abs(np.asarray(out)).reshape(res[1], res[0])
    agree = float(np.mean(np.abs(rec.image - img_t) <= 1e-4 * img_t.max()))
    # --- phasor BP
    t_rp, _ = timed(lambda: refnlos.reconstruct(cap, filter="phasor", wavelength_m=0.03,
                                                sigma_m=0.03, **kw), repeats=IMG_ROUNDS, warmup=1)

    def tal_phasor():
        d2 = _tal_data(cap)
        d2.H = tal.reconstruct.filter_H(d2, filter_name="pf", wl_mean=0.03, wl_sigma=0.03,
                                        progress=False)
        return bp.solve(d2, vol, volume_format=VolumeFormat.N_3,
                        camera_system=CameraSystem.DIRECT_LIGHT, progress=False)
    t_tp, _ = timed(tal_phasor, repeats=tal_rounds, warmup=1)
    record.update(kind="tal", resolution=list(res), n_spads=len(cap.spad_points),
                  n_bins=cap.H.shape[-1], refnlos_runs=IMG_ROUNDS, tal_runs=tal_rounds,
                  refnlos_bp_s=median(t_r), tal_bp_s=median(t_t),
                  bp_ratio=median(t_t) / median(t_r), bp_agreement=agree,
                  refnlos_phasor_s=median(t_rp), tal_phasor_s=median(t_tp),
                  phasor_ratio=median(t_tp) / median(t_rp),
                  refnlos_bp_runs=t_r, tal_bp_runs=t_t, refnlos_phasor_runs=t_rp,
                  tal_phasor_runs=t_tp, warmup="1 untimed call each, same grid, both tools")
    assert agree > 0.95


def test_refnlos_vs_tal_pf_dev(record):
    pytest.importorskip("tal")
    import tal.reconstruct.pf_dev as pf
    from tal.enums import CameraSystem, VolumeFormat
    _quiet_tal()
    cap = _capture("single")
    res = PFDEV_GRID
    t_r, rec = timed(lambda: refnlos.reconstruct(cap, filter="phasor", wavelength_m=0.03,
                                                 sigma_m=0.03, camera="confocal",
                                                 resolution=res, extent=EXTENT),
                     repeats=IMG_ROUNDS, warmup=1)
    vol = _volume(rec)
    status, t_t = "ok", []
    for fal in (True, False):
        data = _tal_data(cap, first_and_last=fal)
        try:
            t_t, _ = timed(lambda: pf.solve(data, wl_mean=0.03, wl_sigma=0.03,
                                            volume_xyz=vol, volume_format=VolumeFormat.X_Y_3,
                                            camera_system=CameraSystem.DIRECT_LIGHT,
                                            nt=data.H.shape[0], compensate_invsq=False,
                                            progress=False), repeats=1, warmup=1)
            status = "ok" if fal else "ok without first/last-bounce delays (tal bug with them)"
            break
        except Exception as exc:   # tal 0.20 bug, see the module docstring
            status = f"failed: {type(exc).__name__}: {str(exc)[:120]}"
    record.update(kind="tal_pf_dev", resolution=list(res), status=status,
                  refnlos_phasor_s=median(t_r), tal_pf_dev_s=median(t_t) if t_t else None,
                  ratio=(median(t_t) / median(t_r)) if t_t else None, runs=IMG_ROUNDS)


@pytest.mark.parametrize("res", FLATLAND_GRIDS, ids=lambda r: f"{r[0]}x{r[1]}")
def test_reconstructions_per_second(benchmark, record, res):
    from refnlos.imaging import filters
    cap = _capture("confocal")
    benchmark.group = "imaging confocal+phasor"
    recs, walls = run_bench(benchmark, lambda: refnlos.reconstruct(
        cap, camera="confocal", filter="phasor", wavelength_m=0.03, sigma_m=0.03,
        resolution=res, extent=EXTENT), rounds=IMG_ROUNDS)
    sigma = filters.phasor_sigma(0.03, 0.03, None)
    t_f, _ = timed(lambda: filters.phasor_filter(cap.H, cap.delta_t_m, 0.03, sigma),
                   repeats=IMG_ROUNDS)
    t = median(walls)
    record.update(kind="recon_rate", resolution=list(res), voxels=res[0] * res[1],
                  n_spads=len(cap.spad_points), n_bins=cap.H.shape[-1], runs=len(walls),
                  wall_s=t, per_second=1.0 / t, filter_s=median(t_f),
                  backprojection_s=max(t - median(t_f), 0.0), mode=cap.mode,
                  wall_runs=list(walls), wall_spread=spread(walls))
    assert recs[-1].image.shape == (res[1], res[0])
