"""estimator="auto", the rel_error target and the set-up caches (issue 17).

Each test compares against an independent expectation: auto against the sum of its parts
rendered separately with other seeds; rel_error's stopping point against the spread of
independent renders; cached set-up against a fresh build; vectorised flattening against the
per-shape function.
"""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from refnlos.scene import load_scene
from refnlos.scene.geometry import flatten_shapes, shape_edges
from refnlos.transport import render
from refnlos.transport import setup_cache
from refnlos.transport.render import (REL_ERROR_BATCH, REL_ERROR_STATISTIC, TransportError, resolve_estimator,
                                      stable_kernel_ir)

FLATLAND_BUNNY = str(Path(__file__).resolve().parents[2] / "scenes" / "flatland" /
                     "article_scenes" / "fig6" / "Non-confocal setup.json")


def _bunny(**capture):
    s = load_scene("Bunny")
    return dataclasses.replace(s, capture=dataclasses.replace(s.capture, **capture))


def _steady(cap):
    return np.asarray(cap.H, np.float64).sum(-1)


def test_builtin_scene_defaults_to_auto_and_records_per_bounce():
    s = _bunny()
    assert s.capture.estimator == "auto"
    cap = render(s, samples=2000, seed=1)
    m = cap.metadata
    assert m["estimator"] == "auto" and m["estimator_used"] == "deterministic"
    assert m["estimator_per_bounce"] == {str(k): ("deterministic" if k == 3 else "connect")
                                         for k in range(s.capture.bounce_min,
                                                        s.capture.bounce_max + 1)}
    # Where the quadrature does not apply, auto is connect; vicinity only when asked.
    assert resolve_estimator("auto", 4, 9) == ("connect", {str(k): "connect"
                                                           for k in range(4, 10)})
    # extruded: the quadrature with the line-source delays (tests/transport/test_extruded.py)
    assert resolve_estimator("auto", 3, 5, extruded=True)[0] == "deterministic"
    assert resolve_estimator("auto", 4, 5, extruded=True)[0] == "connect"
    assert resolve_estimator("auto", 3, 5, temporal=True)[0] == "connect"
    assert resolve_estimator("vicinity", 3, 4)[1] == {"3": "vicinity", "4": "vicinity"}
    ext = render(s, samples=500, seed=1, extruded=True)
    assert ext.metadata["estimator_used"] == "deterministic"


def test_auto_equals_quadrature_third_bounce_plus_connect_higher_orders():
    """auto (bounces 3..11) against deterministic bounce 3 alone + connect bounces 4..11 with
    other seeds. Per SPAD, the steady sums of 8 independent renders on each side give the
    standard errors; the difference of the means divided by the combined error is a
    t-like variable (7 dof per side): |z| of the sum over SPADs < 5 (two-sided p ~ 1e-3 for
    t_7) and the rms of the per-SPAD z < 2 (expected ~1.2)."""
    s = _bunny()
    n, k = 6000, 8
    auto = np.stack([_steady(render(s, samples=n, seed=1 + i)) for i in range(k)])
    det3 = _steady(render(_bunny(bounce_min=3, bounce_max=3), samples=1, seed=0,
                          estimator="deterministic"))
    hi = np.stack([_steady(render(_bunny(bounce_min=4), samples=n, seed=101 + i,
                                  estimator="connect")) for i in range(k)])
    ref = det3[None] + hi
    assert det3.sum() > 0.5 * auto.mean(0).sum()       # bounce 3 is most of the signal
    d = auto.mean(0) - ref.mean(0)
    se = np.sqrt(auto.var(0, ddof=1) / k + ref.var(0, ddof=1) / k)
    ok = se > 0
    z = d[ok] / se[ok]
    tot = auto.sum(-1)
    tref = ref.sum(-1)
    z_tot = (tot.mean() - tref.mean()) / np.sqrt(tot.var(ddof=1) / k + tref.var(ddof=1) / k)
    assert abs(z_tot) < 5, z_tot
    assert np.sqrt(np.mean(z ** 2)) < 2.0, np.sqrt(np.mean(z ** 2))


def test_rel_error_stops_near_target_against_independent_seeds():
    """connect with rel_error = 0.5 %: the render stops with its own estimate <= target; the
    real relative error of renders of that many paths, from the spread of 8 independent
    seeds (rms over SPADs of std/mean of the steady per-SPAD sum), is within a factor 2 of
    the target (the 8-seed spread itself is good to ~10 % after the rms over 64 SPADs)."""
    s = _bunny()
    target = 0.005
    cap = render(s, samples=10 ** 6, seed=11, estimator="connect", rel_error=target)
    m = cap.metadata
    assert m["rel_error_reached"] and m["rel_error_estimate"] <= target
    assert m["rel_error_statistic"] == REL_ERROR_STATISTIC
    n = cap.samples
    assert n < 10 ** 6 and n % REL_ERROR_BATCH == 0
    S = np.stack([_steady(render(s, samples=n, seed=500 + i, estimator="connect"))
                  for i in range(8)])
    mean = S.mean(0)
    ok = mean > 0
    real = float(np.sqrt(np.mean((S.std(0, ddof=1)[ok] / mean[ok]) ** 2)))
    print(f"rel_error target {target}, stopped at {n} paths, real {real:.4f}")
    assert target / 2 <= real <= 2 * target, (real, target, n)


def test_rel_error_auto_needs_fewer_paths_than_connect():
    s = _bunny()
    a = render(s, samples=10 ** 6, seed=3, rel_error=0.005)
    c = render(s, samples=10 ** 6, seed=3, estimator="connect", rel_error=0.005)
    assert a.metadata["rel_error_reached"] and c.metadata["rel_error_reached"]
    # auto's bounce 3 has no variance: the same target takes fewer paths.
    assert a.samples < c.samples


@pytest.mark.parametrize("bad", [0, 1.5, -0.1, "0.01", True])
def test_rel_error_bad_value_is_a_clear_error(bad):
    with pytest.raises(TransportError, match="rel_error"):
        render(_bunny(), samples=10, rel_error=bad)


@pytest.mark.parametrize("estimator", ["connect", "deterministic"])
def test_cached_setup_gives_bit_identical_H(estimator):
    """A render after a cache hit equals the render after a fresh build, bit for bit
    (reproducible accumulation, one thread: the only run-to-run difference left would be
    the cache)."""
    s = load_scene(FLATLAND_BUNNY)
    kw = dict(samples=1500, seed=4, estimator=estimator, reproducible=True, threads=1,
              batch_size=500)
    setup_cache.clear()
    first = render(s, **kw).H
    hits = dict((k, v[0]) for k, v in setup_cache.stats.items())
    second = render(s, **kw).H
    assert setup_cache.stats["occluders"][0] == hits["occluders"] + 1
    if estimator == "deterministic":
        assert setup_cache.stats["quadrature"][0] == hits["quadrature"] + 1
    assert np.array_equal(first, second)
    setup_cache.clear()
    third = render(s, **kw).H            # a fresh build again
    assert np.array_equal(first, third)


def test_cache_keys_follow_the_spads_and_stay_bounded():
    setup_cache.clear()
    s = _bunny()
    for count in (16, 17, 18):             # three SPAD sets: three distinct keys
        sp = dataclasses.replace(s.spads, count=count)
        render(dataclasses.replace(s, spads=sp), samples=200, seed=0, estimator="connect")
    assert setup_cache.stats["occluders"] == [0, 3]
    assert len(setup_cache._occluders) == setup_cache.CACHE_SIZE


def test_vectorised_flattening_equals_per_shape_edges():
    s = load_scene(FLATLAND_BUNNY)
    soup = flatten_shapes(s.objects)
    parts = [shape_edges(sh) for sh in s.objects]
    for k, name in enumerate(("p0", "p1", "n0", "n1")):
        assert np.array_equal(getattr(soup, name), np.concatenate([p[k] for p in parts])), name
    assert np.array_equal(soup.shape_index,
                          np.repeat(np.arange(len(parts)), [len(p[0]) for p in parts]))
    mats = list(soup.materials)
    assert [mats[i] for i in soup.material_index] == [sh.material for sh, p in
                                                      zip(s.objects, parts) for _ in p[0]]


def test_stable_kernel_ir_restores_the_flag():
    """Inside the block (nested too) packet gathers are PACKET_GATHERS whatever the process
    set; after it, the process's own setting again."""
    from refnlos.runtime.backend import drjit
    from refnlos.transport.render import PACKET_GATHERS

    dr = drjit()
    before = dr.flag(dr.JitFlag.PacketOps)
    try:
        for outside in (True, False):
            dr.set_flag(dr.JitFlag.PacketOps, outside)
            with stable_kernel_ir():
                assert dr.flag(dr.JitFlag.PacketOps) == PACKET_GATHERS
                with stable_kernel_ir():
                    assert dr.flag(dr.JitFlag.PacketOps) == PACKET_GATHERS
                assert dr.flag(dr.JitFlag.PacketOps) == PACKET_GATHERS
            assert dr.flag(dr.JitFlag.PacketOps) == outside
    finally:
        dr.set_flag(dr.JitFlag.PacketOps, before)


def test_packet_gathers_keep_H_bit_for_bit_and_the_kernels_cached(monkeypatch):
    """Packet gathers change how the kernels load (one 16-byte load per 4-float record), not
    what: the same H bit for bit with them off and on (reproducible accumulation, one thread).
    With every input uploaded aligned, renders of moved geometry find the compiled kernels
    (expectation 0 compilations after the first render of each, Dr.Jit's kernel history) and
    the tracer kernels contain packet loads."""
    import importlib

    from refnlos.runtime.backend import drjit
    from refnlos.transport.render import _shift

    R = importlib.import_module("refnlos.transport.render")   # the module, not the function
    s = _bunny()
    kw = dict(samples=1000, seed=9, reproducible=True, threads=1, batch_size=500)
    monkeypatch.setattr(R, "PACKET_GATHERS", False)
    off = render(s, **kw).H
    monkeypatch.setattr(R, "PACKET_GATHERS", True)
    on = render(s, **kw).H
    assert np.array_equal(off, on) and on.sum() > 0
    dr = drjit()
    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        compiled, packets = [], []
        for d in (0.0, 0.0, 0.003, 0.006):
            s2 = dataclasses.replace(s, objects=tuple(_shift(o, d, 0.0) for o in s.objects))
            dr.kernel_history()
            render(s2, samples=2000, seed=3)
            h = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            compiled.append(sum(1 for k in h if not k.get("cache_hit")))
            packets.append(sum(1 for k in h if "@gather_" in k["ir"].getvalue()))
        assert compiled[1:] == [0, 0, 0], compiled
        assert min(packets) >= 2, packets            # the path loop and the connection launch
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, old)


def test_auto_is_the_deterministic_engine_bit_for_bit():
    """Where auto resolves to the quadrature + connect, it runs exactly the deterministic
    estimator: same seed, same H (reproducible accumulation, one thread)."""
    s = _bunny()
    kw = dict(samples=1000, seed=9, reproducible=True, threads=1, batch_size=500)
    assert np.array_equal(render(s, estimator="auto", **kw).H,
                          render(s, estimator="deterministic", **kw).H)


def test_rel_error_from_the_scene_file():
    """capture.rel_error in TOML round-trips, is validated like every field, and stops the
    render (its own estimate at or below the target; fewer paths than samples)."""
    from refnlos.scene import dumps_toml, loads_toml
    from refnlos.scene.errors import SceneError

    text = dumps_toml(_bunny(rel_error=0.01))
    assert "rel_error = 0.01" in text
    s = loads_toml(text)
    assert s.capture.rel_error == 0.01
    cap = render(s, samples=10 ** 6, seed=2)
    assert cap.metadata["rel_error_target"] == 0.01
    assert cap.metadata["rel_error_estimate"] <= 0.01 and cap.samples < 10 ** 6
    with pytest.raises(SceneError, match="capture.rel_error"):
        loads_toml(text.replace("rel_error = 0.01", "rel_error = 1.5"))


def test_quadrature_kernel_is_reused_across_geometry_edits():
    """Lane inputs of the bounce-3 quadrature come from NumPy; Dr.Jit annotates the loads with
    the buffer's actual alignment, so unaligned copies made the IR (and the kernel-cache key)
    depend on the allocator and recompiled the quadrature at every geometry edit. With aligned
    inputs, moved geometry reuses the compiled kernel: expectation 0 compilations after the
    first render (Dr.Jit's own kernel history)."""
    from refnlos.runtime.backend import aligned_array, drjit
    from refnlos.transport.render import _shift

    for n, dt in ((1, np.float32), (7, np.float32), (33, np.uint32), (1000, np.float64)):
        a = aligned_array(np.arange(n), dt)
        assert a.ctypes.data % 64 == 0 and a.dtype == dt and np.array_equal(a, np.arange(n))
    dr = drjit()
    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        sc = load_scene("Three segments")
        compiled = []
        for d in (0.0, 0.002, 0.004, 0.006):
            s2 = dataclasses.replace(sc, objects=tuple(_shift(o, d, 0.0) for o in sc.objects))
            dr.kernel_history()
            render(s2, samples=500, estimator="deterministic", threads=1)
            h = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            compiled.append(sum(1 for k in h if not k.get("cache_hit")))
        assert compiled[1:] == [0, 0, 0], compiled
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, old)


def test_bounce3_only_auto_skips_the_zero_monte_carlo_part_bit_for_bit():
    """Bounce 3 alone in a scene without delta materials: the quadrature is the whole answer,
    the kernel (whose deposits would all be skipped) is not launched. Expectation: the render
    that launches it anyway (``internal_force_trace``) gives the same H bit for bit, and a
    scene with a mirror still traces (its bounce-3 paths through the mirror are Monte Carlo)."""
    from refnlos.scene.model import Mirror, Polyline

    s = _bunny(bounce_min=3, bounce_max=3)
    skipped = render(s, samples=3000, seed=3)
    traced = render(s, samples=3000, seed=3, internal_force_trace=True)
    assert skipped.metadata["paths_traced"] == 0 and traced.metadata["paths_traced"] == 3000
    assert skipped.samples == traced.samples == 3000
    assert np.array_equal(skipped.H, traced.H) and skipped.H.sum() > 0
    # rel_error: no Monte Carlo part, so the estimated error is 0 after the minimum batches
    r = render(s, samples=10 ** 6, seed=3, rel_error=0.01)
    assert r.metadata["rel_error_estimate"] == 0.0 and r.samples < 10 ** 6
    assert np.array_equal(r.H, skipped.H)
    # a mirror in the scene: bounce-3 paths through it are traced
    w = s.wall
    mirror = Polyline(points=((w.p0[0] + 0.3, w.p0[1] + 0.5), (w.p0[0] + 0.5, w.p0[1] + 0.6)),
                      material=Mirror())
    sm = dataclasses.replace(s, objects=tuple(s.objects) + (mirror,))
    assert render(sm, samples=500, seed=3).metadata["paths_traced"] == 500


def test_bvh_cache_hit_equals_a_fresh_build():
    """The BVH is memoised on the segments: a second prepare (another mode: the prepared
    data itself is memoised per mode) hits and gives the same tree as a build with the cache
    emptied (every array equal), and a moved segment misses."""
    from refnlos.transport.scene_data import prepare

    s = load_scene(FLATLAND_BUNNY)
    setup_cache.clear()
    a = prepare(s, "confocal")
    b = prepare(s, "single")
    assert setup_cache.stats["bvh"] == [1, 1]
    setup_cache.clear()
    c = prepare(s, "confocal")
    for t in (b, c):
        for f in ("box", "start", "count", "escape", "order"):
            assert np.array_equal(getattr(a.bvh, f), getattr(t.bvh, f)), f
        assert t.bvh.separate_wall == a.bvh.separate_wall
    assert a.bvh.order[-1] == a.wall_id   # the wall stays last (a copy, not the cached tree)
    from refnlos.transport.render import translate_scene

    prepare(translate_scene(s, 1e-3, 0.0), "confocal")
    assert setup_cache.stats["bvh"] == [0, 2]


def test_prepare_memo_is_exact_and_read_only():
    """prepare() is memoised on the identity of the scene's frozen parts: the same scene
    object gives the same read-only SceneData; after setup_cache.clear(), or for an equal
    scene built anew, it is prepared again to equal arrays; another mode, a changed SPAD
    array or a list of laser points (mutable) is prepared anew."""
    import dataclasses as dc

    from refnlos.scene.model import SpadArray
    from refnlos.transport.scene_data import prepare

    s = load_scene(FLATLAND_BUNNY)
    a = prepare(s, "confocal")
    assert prepare(s, "confocal") is a
    with pytest.raises(ValueError):
        a.spads[0, 0] = 1.0                               # shared: read-only
    setup_cache.clear()
    fresh = [prepare(s, "confocal"), prepare(load_scene(FLATLAND_BUNNY), "confocal")]
    for b in fresh:
        assert b is not a
        for f in dc.fields(a):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            if isinstance(va, np.ndarray):
                assert np.array_equal(va, vb), f.name
    assert prepare(s, "single") is not a
    fewer = dc.replace(s, spads=SpadArray(count=16, start=s.spads.start, end=s.spads.end))
    assert len(prepare(fewer, "confocal").spads) == 16
    pts = list(s.spads.positions()[:3])
    lp = dc.replace(s, capture=dc.replace(s.capture, laser_points=pts))
    c = prepare(lp, "exhaustive")
    assert prepare(lp, "exhaustive") is not c and len(c.laser_spots) == 3
    assert c.spads.flags.writeable                        # not memoised: not shared


def test_flatten_memo_is_exact_and_read_only():
    """flatten_scene is memoised on the identity of the objects tuple: the same scene object
    gives the same (read-only) soup; an equal scene built anew is flattened again to the
    same arrays; an edited scene gets its own geometry."""
    from refnlos.scene.geometry import flatten_scene
    from refnlos.transport.render import translate_scene

    s = load_scene(FLATLAND_BUNNY)
    a = flatten_scene(s)
    assert flatten_scene(s) is a
    with pytest.raises(ValueError):
        a.p0[0, 0] = 1.0                                  # shared: read-only
    fresh = flatten_shapes(s.objects)
    for name in ("p0", "p1", "n0", "n1", "material_index", "shape_index", "closed"):
        assert np.array_equal(getattr(a, name), getattr(fresh, name)), name
    moved = translate_scene(s, 0.01, 0.0)
    b = flatten_scene(moved)
    assert b is not a and np.allclose(b.p0, a.p0 + [0.01, 0.0])
