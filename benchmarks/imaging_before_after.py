"""Imaging before/after (issue 17), interleaved in one process, on analytic point captures:
the backprojection kernel of commit 06dc9d6 (before the separable / packed / tiled kernel,
taken from git) against the current one on the same rows, the random-gather yardstick of
bench_imaging.py on the confocal H_f, and the current reconstruct() wall time.

    python3 benchmarks/imaging_before_after.py      # from the repository root, ~3-5 min

Not collected by pytest (not a bench_*.py file); the figures of record are bench_imaging.py's.
"""
import subprocess, sys, tempfile, time, statistics as st, importlib.util
sys.path[:0] = [".", "tests/imaging", "benchmarks"]
import numpy as np
from _imaging_synth import point_capture
from refnlos.imaging import backprojection as new, filters, reconstruct
from refnlos.imaging.reconstruction import voxel_grid
from bench_imaging import yardstick
_old = tempfile.NamedTemporaryFile("w", suffix="_old_bp.py", delete=False)
_old.write(subprocess.run(["git", "show", "06dc9d6:refnlos/imaging/backprojection.py"],
                          capture_output=True, text=True, check=True).stdout)
_old.close()
spec = importlib.util.spec_from_file_location("old_bp", _old.name)
old = importlib.util.module_from_spec(spec); spec.loader.exec_module(old)
EXT = (-1.78, 1.78, -1.0, 1.0)
pts = [(0.6, 0.1), (0.4, -0.3)]
def med(ts): return f"{st.median(ts)*1e3:.0f} ms [{min(ts)*1e3:.0f}-{max(ts)*1e3:.0f}]"
def case(name, cap, res, rounds, extra=()):
    x_m, y_m = voxel_grid(res, EXT); vox = res[0] * res[1]
    Hf = filters.phasor_filter(cap.H, cap.delta_t_m, 0.03, 0.03)
    rows = new.capture_rows(cap, Hf); R = len(rows.kappa)
    kw = dict(delta_t_m=cap.delta_t_m, t_start_m=cap.t_start_m, camera="confocal")
    fns = {"old bp": lambda: old.backproject(rows, x_m, y_m, **kw),
           "new bp": lambda: new.backproject(rows, x_m, y_m, **kw),
           "new reconstruct": lambda: reconstruct(cap, camera="confocal", filter="phasor", wavelength_m=0.03,
                                                  sigma_m=0.03, resolution=res, extent=EXT)}
    if "yardstick" in extra:
        fns["yardstick"] = lambda: yardstick(Hf, vox)
    a = fns["old bp"]()[0]; b = fns["new bp"]()[0]
    for f in fns.values(): f()
    T = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t0 = time.perf_counter(); f(); T[k].append(time.perf_counter() - t0)
    print(f"== {name}: {res[0]}x{res[1]}, {R} rows; max|new-old|/max|old| = {np.abs(a-b).max()/np.abs(a).max():.1e}")
    for k, ts in T.items():
        print(f"  {k:16s} {med(ts):>22s}  {st.median(ts)/(R*vox)*1e9:6.2f} ns/(voxel*row)")
    r = [x / y for x, y in zip(T["old bp"], T["new bp"])]
    print(f"  old/new bp per round: {st.median(r):.2f} [{min(r):.2f}-{max(r):.2f}]")
    if "yardstick" in T:
        r = [x / y for x, y in zip(T["new bp"], T["yardstick"])]
        print(f"  new bp / yardstick per round: {st.median(r):.2f} [{min(r):.2f}-{max(r):.2f}]")
        r = [x / y for x, y in zip(T["old bp"], T["yardstick"])]
        print(f"  old bp / yardstick per round: {st.median(r):.2f} [{min(r):.2f}-{max(r):.2f}]")
    sys.stdout.flush()
    return {k: st.median(v) / (R * vox) for k, v in T.items()}
conf = point_capture(pts, mode="confocal", n_spads=64, n_bins=3333, sigma_m=0.005)
single = point_capture(pts, mode="single", n_spads=128, n_bins=3333, sigma_m=0.005)
ex = point_capture(pts, mode="exhaustive", n_spads=128, n_lasers=16, n_bins=3333, sigma_m=0.005)
case("confocal 64 SPADs", conf, (910, 512), 7, ("yardstick",))
s = case("single 128 SPADs", single, (455, 256), 5)
e = case("exhaustive 16 lasers x 128 SPADs", ex, (455, 256), 3)
for k in ("old bp", "new bp", "new reconstruct"):
    print(f"exhaustive/single per row ({k}): {e[k]/s[k]:.2f}")
