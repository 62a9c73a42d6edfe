"""Timings and the fit history of docs/diff.md: ``python -m refnlos.diff.bench``.

Per scene (Line, Rotated segment; float64, 1 cm pulse, one Dr.Jit thread unless
``--threads``): median of 5 of one forward H (evaluated), one forward-mode Jacobian (5 free
parameters) and one reverse-mode gradient of Σ H²; then the LM fit of the Rotated segment from
5 cm off (albedo 0.35)."""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from . import model as _m
from . import fit, jacobian, parameters, transient, value_and_grad


def _median(f, n=5):
    f()                                            # compile / warm the kernel cache
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    dr = _m.dr
    dr.set_thread_count(a.threads)
    from ..scene import load_scene
    for name in ("Line", "Rotated segment"):
        scene = load_scene(name)
        theta = parameters(scene)

        def fwd():
            H = transient(scene, theta)
            dr.eval(H)
            return H

        t_h = _median(lambda: fwd().numpy())
        t_j = _median(lambda: jacobian(scene, theta))
        t_g = _median(lambda: value_and_grad(lambda H: dr.sum(H * H), scene, theta))
        st = _m._Structure(scene, theta, 0.01)
        print(f"{name}: nodes {st.n_nodes}, pairs {st.n_nodes * st.n_spads}, deposits "
              f"{st.n_nodes * st.n_spads * st.K} (K = {st.K}), H {st.n_spads} x {st.n_bins}: "
              f"forward H {1e3 * t_h:.1f} ms, Jacobian ({len(theta)} free) {1e3 * t_j:.1f} ms, "
              f"reverse gradient {1e3 * t_g:.1f} ms")
    scene = load_scene("Rotated segment")
    theta = parameters(scene)
    target = transient(scene, theta).numpy().reshape(scene.spads.n_spads, -1)
    v0 = theta.values.copy()
    v0[:4] += [0.035, 0.036, -0.04, 0.03]
    v0[4] = 0.35
    t = time.perf_counter()
    res = fit(target, theta.scene(v0), iterations=15)
    total = time.perf_counter() - t
    print("LM fit, Rotated segment, p0/p1 5 cm off, albedo 0.35:")
    print("it  loss-before   |dp0| (m)   |dp1| (m)   albedo        lambda     s")
    for h in res.history:
        e = h["values"] - theta.values
        print(f"{h['iteration']:2d}  {h['loss']:.3e}   {np.hypot(*e[:2]):.3e}   "
              f"{np.hypot(*e[2:4]):.3e}   {h['values'][4]:.10f}  {h['lambda']:.1e}  "
              f"{h['seconds']:.2f}")
    print(f"total {total:.2f} s, final loss {res.loss:.3e}")


if __name__ == "__main__":
    main()
