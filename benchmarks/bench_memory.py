"""Peak memory of a fresh subprocess minus its own baseline (after importing refnlos and running a
tiny warm-up of the same kind, so Dr.Jit's LLVM, thread pool and kernel are in the baseline).
tracemalloc cannot see Dr.Jit's allocations, hence the subprocesses.

How the peak is read: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` is useless in a child of a
big process on Linux — the kernel carries the parent's high-water mark across fork + exec (the
pytest process that ran the exhaustive renders made every child report 1.2 GB). So the child
resets its own high-water mark after the warm-up (``echo 5 > /proc/self/clear_refs``) and reads
``VmHWM − VmRSS(baseline)`` from /proc/self/status; ru_maxrss is recorded as well.

- render: exhaustive 128 × 128 × 3333 (H = 218 MB of float32) and single 256 SPADs × 10⁴ bins;
- imaging: confocal camera + phasor filter at several resolutions → bytes per voxel (fit);
- an over-large request (exhaustive 4096 × 4096 × 10⁵, 6.7 TB of H) must fail before allocating:
  its time to the error and its memory growth are recorded.
"""
import pytest

from _common import ROOT, run_python, size

_PRE = r"""
import json, resource, time
def _status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    return None
def rss_reset():
    # baseline: reset the high-water mark to the current RSS (Linux >= 4.0), return current RSS
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    return _status("VmRSS")
def rss():
    return _status("VmHWM")
def maxrss():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
import refnlos
from _common import scene, with_spads, with_capture
"""

RENDER = _PRE + r"""
def make(n_spads, n_bins):
    return with_spads(scene("line"), n_spads, n_bins)
refnlos.render(make({n_spads_small}, 50), samples=20, mode="{mode}", estimator="connect",
               threads=2)
base = rss_reset()
sc = make({n_spads}, {n_bins})
t0 = time.perf_counter()
cap = refnlos.render(sc, samples={samples}, mode="{mode}", estimator="connect", threads=2)
dt = time.perf_counter() - t0
print(json.dumps(dict(base=base, peak=rss(), H_bytes=int(cap.H.nbytes), shape=list(cap.H.shape),
                      time_s=dt, ru_maxrss=maxrss())))
"""

IMAGING = _PRE + r"""
sc = with_spads(scene("line"), {n_spads}, {n_bins})
cap = refnlos.render(sc, samples=200, mode="confocal", estimator="connect", threads=2)
kw = dict(camera="confocal", filter="phasor", wavelength_m=0.03, sigma_m=0.03,
          extent=(-1.78, 1.78, -1.0, 1.0))
refnlos.reconstruct(cap, resolution=(8, 8), **kw)
base = rss_reset()
t0 = time.perf_counter()
rec = refnlos.reconstruct(cap, resolution=({nx}, {ny}), **kw)
print(json.dumps(dict(base=base, peak=rss(), time_s=time.perf_counter() - t0,
                      image_bytes=int(rec.image.nbytes))))
"""

OVERSIZE = _PRE + r"""
sc = with_spads(scene("line"), {n_spads}, {n_bins})
base = rss_reset()
t0 = time.perf_counter()
try:
    refnlos.render(sc, samples=1, mode="exhaustive", estimator="connect", threads=2)
    err = None
except Exception as exc:
    err = f"{{type(exc).__name__}}: {{exc}}"
print(json.dumps(dict(base=base, peak=rss(), time_s=time.perf_counter() - t0, error=err)))
"""

ENV = {"PYTHONPATH": f"{ROOT}:{ROOT / 'benchmarks'}"}
RENDER_CASES = [
    ("exhaustive", size(128, 8), size(3333, 200), size(20, 5)),
    ("single", size(256, 16), size(10_000, 500), size(20_000, 500)),
]
IMAGING_GRIDS = [size(g, s) for g, s in [((256, 144), (16, 9)), ((910, 512), (32, 18)),
                                         ((1820, 1024), (64, 36))]]


@pytest.mark.parametrize("mode,n_spads,n_bins,samples", RENDER_CASES,
                         ids=lambda v: str(v))
def test_render_peak_memory(record, mode, n_spads, n_bins, samples):
    r = run_python(RENDER.format(mode=mode, n_spads=n_spads, n_bins=n_bins, samples=samples,
                                 n_spads_small=min(n_spads, 8)), ENV)
    delta = r["peak"] - r["base"]
    record.update(kind="memory_render", mode=mode, n_spads=n_spads, n_bins=n_bins,
                  samples=samples, shape=r["shape"], H_bytes=r["H_bytes"], peak_delta=delta,
                  baseline=r["base"], ratio=delta / r["H_bytes"], time_s=r["time_s"],
                  ru_maxrss=r["ru_maxrss"])
    assert r["peak"] >= r["base"]


def test_imaging_memory_per_voxel(record):
    rows = []
    n_bins = size(3333, 300)
    for nx, ny in IMAGING_GRIDS:
        r = run_python(IMAGING.format(n_spads=size(64, 8), n_bins=n_bins, nx=nx, ny=ny), ENV)
        rows.append(dict(resolution=[nx, ny], voxels=nx * ny, peak_delta=r["peak"] - r["base"],
                         time_s=r["time_s"], image_bytes=r["image_bytes"]))
    import numpy as np
    v = np.array([x["voxels"] for x in rows], float)
    m = np.array([x["peak_delta"] for x in rows], float)
    slope, icpt = np.polyfit(v, m, 1) if len(rows) > 1 else (m[0] / v[0], 0.0)
    record.update(kind="memory_imaging", rows=rows, bytes_per_voxel=float(slope),
                  intercept_bytes=float(icpt), n_spads=size(64, 8), n_bins=n_bins)
    assert len(rows) == len(IMAGING_GRIDS)


def test_oversize_request_fails_early(record):
    n_spads, n_bins = size(4096, 512), size(100_000, 100_000)
    r = run_python(OVERSIZE.format(n_spads=n_spads, n_bins=n_bins), ENV)
    record.update(kind="memory_oversize", n_spads=n_spads, n_bins=n_bins,
                  requested_bytes=4 * n_spads * n_spads * n_bins, error=r["error"],
                  time_s=r["time_s"], peak_delta=r["peak"] - r["base"])
    assert r["error"] is not None, "an exhaustive 4096 x 4096 x 1e5 render must be refused"
    assert r["peak"] - r["base"] < 256 << 20
