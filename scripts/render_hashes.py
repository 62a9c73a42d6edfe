"""Fixed-seed H fingerprints of the engine: renders 47 small captures (every material type x
{vicinity, connect, deterministic} x {single, confocal}, plus exhaustive, extruded, temporal,
dispersive, fixed-wavelength, BVH and specialise=False general-kernel cases) with threads=1 and
reproducible=True, and writes {case: [sha256(float32 H)[:16], sum H]} as JSON.

A refactor that keeps the sampling must keep every hash:

    python3 scripts/render_hashes.py /tmp/before.json [REPO_ROOT]     # on the old commit
    python3 scripts/render_hashes.py /tmp/after.json                  # on the new one
    python3 scripts/render_hashes.py --compare /tmp/before.json /tmp/after.json

REPO_ROOT (default: this checkout) is put first on sys.path, so an exported old tree can be
measured (set REFNLOS_SCENES_DIR to a scenes/ folder then). About 1 min on 2 cores.
"""
import sys
from pathlib import Path

if len(sys.argv) == 4 and sys.argv[1] == "--compare":
    import json

    a, b = (json.load(open(p)) for p in sys.argv[2:])
    bad = [k for k in a if a[k][0] != b.get(k, [None])[0]]
    print(f"{len(a)} renders, {len(bad)} differ" + (": " + ", ".join(bad) if bad else ""))
    sys.exit(1 if bad or set(a) != set(b) else 0)
sys.path.insert(0, sys.argv[2] if len(sys.argv) > 2 else str(Path(__file__).resolve().parents[1]))
import dataclasses, hashlib, json, sys, time
import numpy as np
import refnlos
from refnlos.scene.builtin import builtin_scene
from refnlos.scene.model import (Diffuse, Mirror, RoughMirror, Dielectric, RoughDielectric,
                                 BK7_SELLMEIER_B, BK7_SELLMEIER_C)
from refnlos.transport.temporal import ExponentialDelay  # noqa
R = dataclasses.replace

def mats(sc, ms, wall=None):
    objs = tuple(R(o, material=m) for o, m in zip(sc.objects, ms))
    sc = R(sc, objects=objs)
    if wall is not None:
        sc = R(sc, wall=R(sc.wall, material=wall))
    return sc

three = builtin_scene("Three segments")
circle = builtin_scene("Circle")
scenes = {
    "three_diffuse": three,
    "three_mix": mats(three, [Mirror(0.9), RoughMirror(0.3, 0.8), Diffuse(0.7)]),
    "circle_diel": R(three, objects=three.objects + mats(circle, [Dielectric(1.5)]).objects),
    "circle_rdiel": R(three, objects=mats(three, [RoughMirror(0.4), Diffuse(0.6), Mirror(1.0)]).objects + mats(circle, [RoughDielectric(0.3, 1.4)]).objects),
    "circle_rmirror_wallrough": mats(circle, [RoughMirror(0.2)], wall=RoughMirror(0.5)),
    "twoboxes": builtin_scene("Two boxes"),
}
out = {}
def run(name, sc, **kw):
    t0 = time.time()
    kw.setdefault("samples", 3000)
    cap = refnlos.render(sc, seed=7, threads=1, reproducible=True, **kw)
    H = np.asarray(cap.H, np.float32)
    out[name] = [hashlib.sha256(H.tobytes()).hexdigest()[:16], float(H.sum())]
    print(name, out[name], f"{time.time()-t0:.1f}s", flush=True)

for sn, sc in scenes.items():
    for est in ("vicinity", "connect", "deterministic"):
        for mode in ("single", "confocal"):
            run(f"{sn}/{est}/{mode}", sc, estimator=est, mode=mode,
                samples=3000 if mode == "single" else 300)
sc = scenes["three_mix"]
run("three_mix/connect/exhaustive", sc, estimator="connect", mode="exhaustive", samples=200)
run("three_mix/connect/single/extruded", sc, estimator="connect", extruded=True)
run("three_mix/vicinity/single/extruded", sc, estimator="vicinity", extruded=True)
run("three_mix/connect/single/general", sc, estimator="connect", specialise=False)
run("circle_rdiel/vicinity/single/general", scenes["circle_rdiel"], estimator="vicinity", specialise=False)
run("three_mix/connect/single/temporal", sc, estimator="connect",
    emitter_profile=ExponentialDelay(lifetime_m=0.05), sensor_profile=ExponentialDelay(lifetime_m=0.02),
    scattering_delays={Diffuse(0.7): ExponentialDelay(lifetime_m=0.03), Diffuse(0.5): ExponentialDelay(lifetime_m=0.01)})
disp = R(three, objects=three.objects + mats(circle, [Dielectric(1.5, BK7_SELLMEIER_B, BK7_SELLMEIER_C)]).objects)
run("circle_disp/vicinity/single", disp, estimator="vicinity")
run("circle_disp/connect/single", disp, estimator="connect")
run("circle_disp/connect/single/wl", disp, estimator="connect", wavelength_nm=500.0)
run("bunny/connect/single", builtin_scene("Bunny"), estimator="connect", samples=500)
run("bunny/vicinity/single", builtin_scene("Bunny"), estimator="vicinity", samples=3000)
json.dump(out, open(sys.argv[1], "w"), indent=1)
print(len(out), "renders", refnlos.__file__)
