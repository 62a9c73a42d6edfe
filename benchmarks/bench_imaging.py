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

import numpy as np
import pytest

import refnlos
from _common import REPEATS, median, run_bench, scene, shrink, size, spread, timed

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
