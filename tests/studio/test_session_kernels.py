"""Geometry edits in the studio reuse the compiled tracer kernel (issue #16: "geometry edits must
not recompile kernels").

Independent expectation: Dr.Jit's kernel history. In the studio process (:func:`stable_kernel_ir`
turned packet ops off for the other kernels), renders of the Bunny moved by 0 and 1 cm (as a
drag does) must trace the tracer kernels (the path loop and the connection launch) each with
one and the same hash, and every launch after the first must be a cache hit. (Before the
render kernels' inputs were uploaded aligned, packet gathers were decided by where NumPy put
an input: 1088–1146 operations for the same scene.) The render kernels trace with their packet
gathers on (transport.render.PACKET_GATHERS): checked in the kernel IR."""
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
        mains, connects = [], []
        for k in range(5):
            dr.kernel_history()   # clears the history
            for _ in api.render_progressive(_shifted(sc, 0.01 * (k % 2)), batch_size=2000,
                                            samples=2000, cells=False):
                pass
            jit = [e for e in dr.kernel_history() if e.get("type") == dr.KernelType.JIT]
            # the path loop: one lane per path (2000); after it, the launch that connects the
            # recorded vertices (tracer.ConnectionRecords). The occluder lists' build, when
            # the geometry changed, runs before them.
            i = max((j for j, e in enumerate(jit) if e.get("size") == 2000),
                    key=lambda j: jit[j].get("operation_count", 0))
            mains.append(jit[i])
            connects.append(jit[-1])
            assert i < len(jit) - 1, "no connection launch after the path loop"
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        off = not dr.flag(dr.JitFlag.PacketOps)
        dr.set_flag(dr.JitFlag.PacketOps, packet_ops)   # process-wide: leave it as found
    assert off
    for launches in (mains, connects):
        assert all("@gather_" in m["ir"].getvalue() for m in launches)   # packet gathers
        hashes = {m["hash"] for m in launches}
        assert len(hashes) == 1, [(m["operation_count"], m["hash"]) for m in launches]
        assert all(m["cache_hit"] for m in launches[1:]), [m["cache_hit"] for m in launches]
