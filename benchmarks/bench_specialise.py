"""What the kernel's specialisations buy, as ratios of median render times from interleaved A/B
runs in one process (kernels compiled by a warm-up render of each variant first):

- **material specialisation**: the default kernel compiles only the material code the scene uses;
  ``render(..., specialise=False)`` compiles the general kernel (mirror, dielectric, rough mirror
  and rough dielectric branches) — on diffuse-only scenes (target ≥ 1.3×);
- **time-window culling**: the engine has no switch for it (paths stop once
  τ + dist(x, wall) + min_s |x_s − x_s0| ≥ t_max); it is emulated by keeping the 3333 bins and
  stretching Δt so that t_max = 1000 m (culling never fires before bounce 11 or escape) versus
  the Flatland window t_max = 10 m and a short one, t_max = 3 m — on open scenes (paths leave
  the absorbing scene box) and on Line inside a diffuse enclosure (paths only stop at bounce 11
  or by the window);
- **bounce window** 3..3 versus 3..11.
"""
import time

import pytest

import refnlos
from _common import REPEATS, SMOKE, median, scene, shrink, size, with_capture

AB_REPEATS = size(max(REPEATS, 5), 1)
PATHS = dict(connect=dict(line=150_000, three=150_000, infinity=300_000, bunny=5_000,
                          closed=20_000),
             vicinity=dict(line=2_000_000, three=2_000_000, infinity=2_000_000, bunny=100_000,
                           closed=200_000))


def _sc(key):
    return shrink(scene(key))


def _ab(variants, samples, estimator):
    """Interleaved timings of named (scene, render kwargs) variants; medians + vertices/path."""
    for sc, kw in variants.values():       # compile every variant first, at the timed size
        refnlos.render(sc, samples=samples, estimator=estimator, threads=2, seed=10_000, **kw)
    t = {k: [] for k in variants}
    vpp = {}
    for rep in range(AB_REPEATS):
        for name, (sc, kw) in variants.items():
            t0 = time.perf_counter()
            cap = refnlos.render(sc, samples=samples, estimator=estimator, threads=2,
                                 seed=rep, **kw)
            t[name].append(time.perf_counter() - t0)
            vpp[name] = cap.metadata["vertices"] / samples
    return {k: median(v) for k, v in t.items()}, t, vpp


def _ratio_spread(raw, num, den):
    """(min, max) of the per-pair ratios num/den of interleaved runs."""
    r = [a / b for a, b in zip(raw[num], raw[den])]
    return [min(r), max(r)] if len(r) >= 2 else None


@pytest.mark.parametrize("estimator", ("connect", "vicinity"))
@pytest.mark.parametrize("key", ("line", "three", "bunny") if not SMOKE else ("line",))
def test_material_specialisation(record, key, estimator):
    sc = _sc(key)
    n = size(PATHS[estimator][key], 1_000)
    med, raw, vpp = _ab({"specialised": (sc, {}), "general": (sc, dict(specialise=False))},
                        n, estimator)
    record.update(kind="specialise", key=key, scene=sc.name, estimator=estimator, samples=n,
                  runs=AB_REPEATS, times=med, raw=raw,
                  ratio=med["general"] / med["specialised"],
                  ratio_spread=_ratio_spread(raw, "general", "specialised"))
    assert med["general"] > 0


@pytest.mark.parametrize("estimator", ("connect", "vicinity"))
@pytest.mark.parametrize("key", ("infinity", "three", "closed") if not SMOKE else ("closed",))
def test_time_window_culling(record, key, estimator):
    sc = _sc(key)
    nb = sc.capture.n_bins
    variants = {f"t_max={tm:g} m": (with_capture(sc, delta_t_m=tm / nb), {})
                for tm in (3.0, 10.0, 1000.0)}
    n = size(PATHS[estimator][key], 1_000)
    med, raw, vpp = _ab(variants, n, estimator)
    record.update(kind="culling", key=key, scene=sc.name, estimator=estimator, samples=n,
                  runs=AB_REPEATS, times=med, raw=raw, vertices_per_path=vpp,
                  ratio_1000_vs_10=med["t_max=1000 m"] / med["t_max=10 m"],
                  ratio_10_vs_3=med["t_max=10 m"] / med["t_max=3 m"],
                  ratio_spread=_ratio_spread(raw, "t_max=1000 m", "t_max=10 m"))
    assert vpp["t_max=1000 m"] >= vpp["t_max=3 m"]


@pytest.mark.parametrize("estimator", ("connect", "vicinity"))
@pytest.mark.parametrize("key", ("line", "infinity", "three") if not SMOKE else ("line",))
def test_bounce_window(record, key, estimator):
    sc = _sc(key)
    variants = {"3..3": (with_capture(sc, bounce_min=3, bounce_max=3), {}),
                "3..11": (with_capture(sc, bounce_min=3, bounce_max=11), {})}
    n = size(PATHS[estimator][key], 1_000)
    med, raw, vpp = _ab(variants, n, estimator)
    record.update(kind="bounces", key=key, scene=sc.name, estimator=estimator, samples=n,
                  runs=AB_REPEATS, times=med, raw=raw, vertices_per_path=vpp,
                  ratio=med["3..11"] / med["3..3"],
                  ratio_spread=_ratio_spread(raw, "3..11", "3..3"))
    assert vpp["3..11"] >= vpp["3..3"]
