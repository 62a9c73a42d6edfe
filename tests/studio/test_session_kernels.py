"""Geometry edits in the studio reuse the compiled tracer kernel (issue #16: "geometry edits must
not recompile kernels").

Independent expectation: Dr.Jit's kernel history. After :func:`stable_kernel_ir`, renders of the
Bunny moved by 0 and 1 cm (as a drag does) in one process must trace the tracer kernel with one
and the same hash, and every launch after the first must be a cache hit. Without it the hash
varies from render to render (packet gathers decided by run-time state; measured 1088–1146
operations for the same scene)."""
import dataclasses as dc

from refnlos import api
from refnlos.studio.session import stable_kernel_ir


def _shifted(scene, dx):
    return scene.replace(objects=tuple(
        dc.replace(o, p0=(o.p0[0] + dx, o.p0[1]), p1=(o.p1[0] + dx, o.p1[1]))
        for o in scene.objects))


def test_geometry_edits_reuse_the_tracer_kernel():
    from refnlos.runtime.backend import drjit

    dr = drjit()
    packet_ops = dr.flag(dr.JitFlag.PacketOps)
    stable_kernel_ir()
    sc = api.load_scene("Bunny")
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        mains = []
        for k in range(5):
            dr.kernel_history()   # clears the history
            for _ in api.render_progressive(_shifted(sc, 0.01 * (k % 2)), batch_size=2000,
                                            samples=2000, cells=False):
                pass
            jit = [e for e in dr.kernel_history() if e.get("type") == dr.KernelType.JIT]
            mains.append(max(jit, key=lambda e: e.get("operation_count", 0)))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        off = not dr.flag(dr.JitFlag.PacketOps)
        dr.set_flag(dr.JitFlag.PacketOps, packet_ops)   # process-wide: leave it as found
    assert off
    hashes = {m["hash"] for m in mains}
    assert len(hashes) == 1, [(m["operation_count"], m["hash"]) for m in mains]
    assert all(m["cache_hit"] for m in mains[1:]), [m["cache_hit"] for m in mains]


def test_a_studio_render_flattens_its_geometry_once_and_other_callers_are_untouched(monkeypatch):
    """Independent expectation: the number of calls of the engine's flatten_scene. Without the
    studio's cache a render calls it 3 times (check_precision, prepare, _warn_suspicious); in a
    studio session thread once per geometry, and the cached soup is the engine's, array for
    array. Outside the session threads every call reaches the engine."""
    import threading

    import numpy as np

    from refnlos.scene import geometry
    from refnlos.studio import session as S

    S.share_flattened_geometry()
    calls = []
    original = S._FLATTEN_ORIGINAL
    monkeypatch.setattr(S, "_FLATTEN_ORIGINAL", lambda sc, **kw: calls.append(1) or
                        original(sc, **kw))
    sc = _shifted(api.load_scene("Bunny"), 0.003)
    out = {}

    def studio_thread():
        S._STUDIO_THREAD.on = True
        r = S._Render(sc, 200, 200)
        r.next()
        r.close()
        out["soup"] = geometry.flatten_scene(sc)

    t = threading.Thread(target=studio_thread)
    t.start()
    t.join()
    assert len(calls) == 1
    want = original(sc)
    for f in ("p0", "p1", "n0", "n1", "material_index", "shape_index", "closed"):
        assert np.array_equal(getattr(out["soup"], f), getattr(want, f)), f
    assert out["soup"].materials == want.materials
    calls.clear()
    for _ in api.render_progressive(sc, batch_size=200, samples=200, cells=False):
        pass
    # this (non-studio) thread: the engine's own calls, every one (3 in the engine of this
    # commit; fewer if the engine itself stops repeating the flatten)
    assert len(calls) >= 1 and geometry.flatten_scene(sc) is not geometry.flatten_scene(sc)
