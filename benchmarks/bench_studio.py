"""Studio latency benchmark, driven through a real browser (not a timed test: run it by hand).

    python3 benchmarks/bench_studio.py [--edits 15] [--seconds 8] [--json out.json]

Starts the studio in this process, opens it in headless Debian chromium (selenium +
chromium-driver) and measures, as the page sees it:

1. **edit → first updated reconstruction** on the Bunny at 256×144: the Bunny (one 779-segment
   object) is moved by 1 cm per edit through the page's own edit path (the same code a drag
   runs); the time from the page sending the edited scene to the page receiving the first frame
   of that edit (page clock), and the server's part (edit received → frame sent). Goal ≤ 0.5 s.
   One real mouse drag (selenium pointer actions) is measured the same way.
2. **kernel compilations per geometry edit**: Dr.Jit's kernel history (``JitFlag.KernelHistory``)
   over each edit: kernels launched, in-memory cache hits, compiled (not in the cache). Goal:
   0 compiled after the first render.
3. **updates per second on the Line** at 256×144: frames the page receives per second of a
   steady render, and while an edit arrives every 50 ms (a continuous drag). Goal ≥ 10/s.
4. **issue #34's latencies** (``--issue34``; ``--issue34-only`` runs only these), page clock
   (``performance.now()`` from the page sending a message to the page receiving its answer),
   ``--reps`` times each: the Bunny at 910×512, one real mouse drag, last edit → first image
   (goal ≤ 0.9 s); the Line at 227×128, edit → first image (≤ 0.15 s); a gate-time scrub after
   the render ended → the re-imaged frame (≤ 0.2 s); a filter switch → its first frame
   (≤ 1 s); Stop while a steady-state image is being computed → the page shows "stopped"
   (≤ 0.2 s; the steady-state image made to take ~4 s so that Stop lands in it), and an edit
   in the same situation → its first frame.

Prints a table (medians with the 10–90 % range) and optionally writes JSON. The machine's other
load changes the figures: quote them with the machine's state.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "studio"))


def _q(xs, q):
    xs = sorted(xs)
    if not xs:
        return float("nan")
    i = min(len(xs) - 1, max(0, round(q * (len(xs) - 1))))
    return xs[i]


def _loadavg():
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"


def _summ(xs):
    return {"median": statistics.median(xs), "p10": _q(xs, 0.1), "p90": _q(xs, 0.9),
            "n": len(xs)}


class _KernelLog:
    """Dr.Jit's kernel history of the studio's engine calls.

    The history (and the flag that turns it on) is per thread, and the studio runs the engine
    in a worker thread per tab; so the session module's ``api`` is wrapped: each call turns the
    history on in the calling thread and, after it (after each batch of a progressive render),
    appends (render number, JIT kernels launched, in-memory cache hits) to ``records``.
    """

    def __init__(self, dr, api):
        self.dr, self.api, self.records, self.renders = dr, api, [], 0

    def _drain(self, render):
        dr = self.dr
        h = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
        self.records.append((render, len(h), sum(1 for k in h if k.get("cache_hit"))))

    def render_progressive(self, scene, **kw):
        self.renders += 1
        r = self.renders
        self.dr.set_flag(self.dr.JitFlag.KernelHistory, True)
        self.dr.kernel_history()      # drop what came before
        for cap in self.api.render_progressive(scene, **kw):
            self._drain(r)
            yield cap

    def reconstruct(self, cap, **kw):
        self.dr.set_flag(self.dr.JitFlag.KernelHistory, True)
        out = self.api.reconstruct(cap, **kw)
        self._drain(0)
        return out

    def __getattr__(self, name):
        return getattr(self.api, name)

    def summary(self, since_render):
        """(renders, launched, hits, compiled) of the renders numbered > since_render (their
        batches; imaging is recorded as render 0 and counted separately)."""
        rs = [r for r in self.records if r[0] > since_render]
        n = sum(r[1] for r in rs)
        h = sum(r[2] for r in rs)
        return len({r[0] for r in rs}), n, h, n - h


def _recompile_repro() -> int:
    import dataclasses as dc

    import drjit as dr

    from refnlos import api

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    sc = api.load_scene("Bunny")
    print("render  shift_m  batch  tracer kernel: operations, cache hit")
    for k in range(8):
        dx = 0.01 * (k % 2)
        s2 = sc.replace(objects=tuple(dc.replace(o, p0=(o.p0[0] + dx, o.p0[1]),
                                                 p1=(o.p1[0] + dx, o.p1[1]))
                                      for o in sc.objects))
        bs = 5000 if k % 3 == 0 else 2000
        dr.kernel_history()
        for _ in api.render_progressive(s2, batch_size=bs, cells=False, samples=bs):
            pass
        jit = [e for e in dr.kernel_history() if e.get("type") == dr.KernelType.JIT]
        main_k = max(jit, key=lambda e: e.get("operation_count", 0))
        print(f"{k:6d}  {dx:7.2f}  {bs:5d}  {main_k.get('operation_count')}, "
              f"{bool(main_k.get('cache_hit'))}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edits", type=int, default=15, help="geometry edits on the Bunny")
    ap.add_argument("--seconds", type=float, default=8.0, help="window of the updates/s count")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--issue34", action="store_true", help="also measure issue #34's latencies")
    ap.add_argument("--issue34-only", action="store_true",
                    help="measure only issue #34's latencies")
    ap.add_argument("--reps", type=int, default=8, help="repetitions of each issue #34 figure")
    ap.add_argument("--recompile-repro", action="store_true",
                    help="only the API-level reproduction of the kernel recompilations (no "
                         "browser): render_progressive on the Bunny shifted by 0-1 cm, twice "
                         "each, printing each render's tracer-kernel operation count and "
                         "whether it was a cache hit")
    args = ap.parse_args(argv)
    if args.recompile_repro:
        return _recompile_repro()
    if args.issue34_only:
        return _issue34_main(args)

    import drjit as dr
    from selenium.webdriver.common.action_chains import ActionChains
    from studio_helpers import make_driver, wait_for

    from refnlos import api
    from refnlos.studio import StudioServer
    from refnlos.studio import session as session_module

    klog = _KernelLog(dr, api)
    session_module.api = klog
    bunny = api.load_scene("Bunny")
    bunny = bunny.replace(reconstruction=dataclasses.replace(bunny.reconstruction,
                                                             resolution=(256, 144)))
    srv = StudioServer(bunny, "127.0.0.1", 0).start()
    d = make_driver()
    res: dict = {"machine": "shared 2-core CPU (other jobs running)", "grid": [256, 144],
                 "loadavg_start": _loadavg()}
    try:
        d.get(srv.url)

        def first_frame_of_current(timeout=60):
            return wait_for(lambda: d.execute_script(
                "return (studio.seq in studio.firstFrameOf) && studio.lastFrame.header.seq "
                ">= studio.seq ? studio.latency[0] : null"), timeout, "the edit's first frame")

        wait_for(lambda: d.execute_script("return studio.frames >= 3"), 120, "first frames")
        first_render = klog.summary(0)
        res["bunny_first_render_kernels"] = dict(zip(("renders", "launched", "cache_hits",
                                                      "compiled"), first_render))
        page_s, server_s = [], []
        for i in range(args.edits):
            time.sleep(0.3)          # the render runs between edits, as when a user edits
            d.execute_script("edit((sc) => translate(sc.objects[0], 0.01, 0));")
            lat = first_frame_of_current()
            page_s.append(lat["page_s"])
            server_s.append(lat["server_s"])
        time.sleep(0.3)
        res["bunny_edit_to_first_image_page_s"] = _summ(page_s)
        res["bunny_edit_to_first_image_server_s"] = _summ(server_s)
        res["bunny_kernels_after_geometry_edits"] = dict(zip(
            ("renders", "launched", "cache_hits", "compiled"), klog.summary(1)))
        # one real mouse drag of the Bunny by 40 px
        el = d.find_element("css selector", 'path.shape[data-idx="0"]')
        before = klog.renders
        ActionChains(d).move_to_element(el).click_and_hold().move_by_offset(-20, 0) \
            .move_by_offset(-20, 0).release().perform()
        lat = first_frame_of_current()
        res["bunny_mouse_drag_last_edit_to_first_image_page_s"] = lat["page_s"]
        res["bunny_mouse_drag_kernels_compiled"] = klog.summary(before)[3]

        # updates per second on the Line
        d.execute_script("studio.seq += 1; studio.sentAt[studio.seq] = performance.now();"
                         "send({type: 'open', seq: studio.seq, name: 'Line'});")
        wait_for(lambda: d.execute_script("return studio.scene.name") == "Line", 30, "Line")
        d.execute_script("edit((sc) => { sc.reconstruction.resolution = [256, 144]; "
                         "sc.capture.samples = 100000000; });")
        first_frame_of_current()
        time.sleep(1.0)
        f0 = d.execute_script("return studio.frames")
        t0 = time.perf_counter()
        time.sleep(args.seconds)
        f1 = d.execute_script("return studio.frames")
        res["line_updates_per_s_steady"] = (f1 - f0) / (time.perf_counter() - t0)
        # a continuous drag: an edit every 50 ms; count frames and distinct edits shown
        d.execute_script("""
            studio._dragFrames = 0; studio._dragSeqs = new Set();
            const f0 = studio.frames;
            studio._timer = setInterval(() => {
              edit((sc) => translate(sc.objects[0], 0.002 * Math.sin(performance.now() / 300), 0), false);
            }, 50);
            studio._seen = setInterval(() => { if (studio.lastFrame) studio._dragSeqs.add(studio.lastFrame.header.seq); }, 5);
            studio._f0 = f0;""")
        t0 = time.perf_counter()
        time.sleep(args.seconds)
        out = d.execute_script("clearInterval(studio._timer); clearInterval(studio._seen);"
                               "return [studio.frames - studio._f0, studio._dragSeqs.size];")
        el = time.perf_counter() - t0
        res["line_updates_per_s_while_dragging"] = out[0] / el
        res["line_distinct_edits_shown_per_s_while_dragging"] = out[1] / el
        if args.issue34:
            res["issue34"] = issue34(d, srv, args.reps)
        res["browser_errors"] = [l["message"] for l in d.get_log("browser")
                                 if l["level"] == "SEVERE"]
    finally:
        d.quit()
        srv.stop()
    res["loadavg_end"] = _loadavg()

    def fmt(s):
        return f"{s['median']:.3f} s (10-90 %: {s['p10']:.3f}-{s['p90']:.3f}, n={s['n']})"
    print("studio benchmark (headless chromium, this machine: shared, other jobs running)")
    print(f"  Bunny 256x144 edit -> first updated image, page : "
          f"{fmt(res['bunny_edit_to_first_image_page_s'])}   goal <= 0.5 s")
    print(f"  Bunny 256x144 edit -> first updated image, server: "
          f"{fmt(res['bunny_edit_to_first_image_server_s'])}")
    k0, k = res["bunny_first_render_kernels"], res["bunny_kernels_after_geometry_edits"]
    print(f"  Dr.Jit JIT kernels of the renders (imaging not counted): first render launched "
          f"{k0['launched']}, compiled {k0['compiled']}; the {k['renders']} renders after "
          f"geometry edits launched {k['launched']}, cache hits {k['cache_hits']}, compiled "
          f"{k['compiled']}   goal 0")
    print(f"  Bunny real mouse drag: last edit -> first image "
          f"{res['bunny_mouse_drag_last_edit_to_first_image_page_s']:.3f} s, kernels compiled "
          f"{res['bunny_mouse_drag_kernels_compiled']}")
    print(f"  Line 256x144 updates/s: steady {res['line_updates_per_s_steady']:.1f}, while "
          f"dragging {res['line_updates_per_s_while_dragging']:.1f} "
          f"({res['line_distinct_edits_shown_per_s_while_dragging']:.1f} distinct edits/s)   "
          "goal >= 10/s")
    print(f"  load average (1, 5, 15 min) at start {res['loadavg_start']}, at end "
          f"{res['loadavg_end']} (2 cores)")
    if "issue34" in res:
        _print34(res["issue34"])
    if res["browser_errors"]:
        print("  browser errors:", res["browser_errors"])
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


# ---------------------------------------------------------------------------- issue #34
def _fmt(s):
    return (f"{s['median']:.3f} s (10-90 %: {s['p10']:.3f}-{s['p90']:.3f}, "
            f"min {s['min']:.3f}, max {s['max']:.3f}, n={s['n']})")


def _summ2(xs):
    d = _summ(xs)
    d.update(min=min(xs), max=max(xs))
    return d


def issue34(d, srv, reps: int) -> dict:
    """Issue #34's "Done when" latencies through the page (see the module docstring)."""
    from selenium.webdriver.common.action_chains import ActionChains
    from studio_helpers import wait_for

    from refnlos.studio import session as session_module

    js = d.execute_script
    out: dict = {}

    def first_frame(seq, timeout=60):
        return wait_for(lambda: js(
            "const l = studio.latency.find((r) => r.seq === arguments[0]); return l || null;",
            seq), timeout, f"the first frame of edit {seq}")

    def open_scene(name, grid, samples=None):
        js("const s = document.getElementById('builtin'); s.value = arguments[0];"
           "s.dispatchEvent(new Event('change'));", name)
        wait_for(lambda: js("return studio.scene.name") == name, 30, name)
        js("edit((sc) => { sc.reconstruction.resolution = arguments[0];"
           " if (arguments[1]) sc.capture.samples = arguments[1]; });", grid, samples)
        first_frame(js("return studio.seq"))

    def choose(selector, value):
        js("const s = document.querySelector(arguments[0]); s.value = arguments[1];"
           "s.dispatchEvent(new Event('change'));", selector, value)

    # 1. the Bunny at 910 x 512: real mouse drags, last edit -> first image
    open_scene("Bunny", [910, 512])
    time.sleep(1.0)
    drag = []
    svg = d.find_element("id", "scene")
    for i in range(reps):
        # grab the Bunny on its outline (the midpoint of its first segment), as any page can
        seq0 = js("return studio.seq")
        x, y = js("const r = studio.scene.objects[0].segments[0];"
                  "return [px((r[0] + r[2]) / 2), py((r[1] + r[3]) / 2)];")
        w, h = svg.size["width"], svg.size["height"]
        sgn = -1 if i % 2 == 0 else 1
        ActionChains(d).move_to_element_with_offset(svg, x - w / 2, y - h / 2).click_and_hold() \
            .move_by_offset(10 * sgn, 0).move_by_offset(10 * sgn, 0).release().perform()
        seq = js("return studio.seq")
        if seq == seq0:
            raise RuntimeError("the drag did not edit the scene")
        drag.append(first_frame(seq)["page_s"])
        time.sleep(0.5)
    out["bunny_910x512_drag_last_edit_to_first_image_page_s"] = _summ2(drag)

    # 2. the Line at 227 x 128: edit -> first image
    open_scene("Line", [227, 128], 100_000_000)
    time.sleep(1.0)
    line, line_srv = [], []
    for i in range(reps):
        js("edit((sc) => translate(sc.objects[0], arguments[0], 0));", 0.01 * (-1) ** i)
        lat = first_frame(js("return studio.seq"))
        line.append(lat["page_s"])
        line_srv.append(lat["server_s"])
        time.sleep(0.3)
    out["line_227x128_edit_to_first_image_page_s"] = _summ2(line)
    out["line_227x128_edit_to_first_image_server_s"] = _summ2(line_srv)

    # 3. a gate scrub after the render ended -> the re-imaged frame (Line 227 x 128)
    js("edit((sc) => { sc.capture.samples = 50000; });")
    # (studio.state: this page's status line; "#conn" carried it before issue #34)
    wait_for(lambda: "done" in js("return studio.state || document.getElementById('conn')"
                                  ".textContent"), 120, "the render to end")
    choose("select[data-path='reconstruction.camera']", "time-gated")
    first_frame(js("return studio.seq"))
    gate, gate_srv = [], []
    for i in range(reps):
        js("const g = document.getElementById('gate'); g.value = arguments[0];"
           "g.dispatchEvent(new Event('input'));", 0.6 + 0.15 * i)
        lat = first_frame(js("return studio.seq"))
        gate.append(lat["page_s"])
        gate_srv.append(lat["server_s"])
        time.sleep(0.2)
    out["gate_reimage_after_render_page_s"] = _summ2(gate)
    out["gate_reimage_after_render_server_s"] = _summ2(gate_srv)

    # 4. filter switches (after the render; Line 227 x 128)
    choose("select[data-path='reconstruction.camera']", "confocal")
    first_frame(js("return studio.seq"))
    filt = []
    order = ["laplacian", "log", "none", "phasor"]
    for i in range(reps):
        choose("select[data-path='reconstruction.filter']", order[i % len(order)])
        filt.append(first_frame(js("return studio.seq"))["page_s"])
        time.sleep(0.2)
    out["filter_switch_page_s"] = _summ2(filt)

    # 5. Stop (and an edit) while a steady-state image is being computed (Line 910 x 512;
    #    the image planned at ~4 s so that Stop lands inside it)
    if not js("return !!document.getElementById('busy')"):
        out["stop_during_steady_state_image_page_s"] = None    # a page before issue #34
        return out
    old = session_module.STEADY_FRAME_S
    session_module.STEADY_FRAME_S = 4.0
    try:
        js("edit((sc) => { sc.reconstruction.resolution = [910, 512]; sc.capture.samples = "
           "100000000; });")
        first_frame(js("return studio.seq"))
        choose("select[data-path='reconstruction.camera']", "steady-state")
        stop, edit_s = [], []
        for i in range(reps):
            js("edit((sc) => { sc.capture.seed = arguments[0]; });", 100 + i)   # a new render
            wait_for(lambda: js("return !document.getElementById('busy').hidden"), 60, "busy")
            time.sleep(0.4)
            if i % 2 == 0:
                js("""window._t = {}; const st = document.getElementById('state');
                      window._ob = new MutationObserver(() => {
                        if (st.textContent === 'stopped' && !_t.stopped) _t.stopped = performance.now(); });
                      _ob.observe(st, {childList: true, characterData: true, subtree: true});
                      _t.click = performance.now(); document.getElementById('stop').click();""")
                t = wait_for(lambda: js("return window._t.stopped ? window._t.stopped - "
                                        "window._t.click : null"), 30, "stopped")
                js("window._ob.disconnect();")
                stop.append(t / 1000.0)
            else:    # an edit (the camera back to confocal) while the image is computed
                choose("select[data-path='reconstruction.camera']", "confocal")
                edit_s.append(first_frame(js("return studio.seq"))["page_s"])
                choose("select[data-path='reconstruction.camera']", "steady-state")
            time.sleep(0.3)
        out["stop_during_steady_state_image_page_s"] = _summ2(stop)
        if edit_s:
            out["edit_during_steady_state_image_to_first_image_page_s"] = _summ2(edit_s)
    finally:
        session_module.STEADY_FRAME_S = old
    return out


def _print34(r):
    goals = {"bunny_910x512_drag_last_edit_to_first_image_page_s": 0.9,
             "line_227x128_edit_to_first_image_page_s": 0.15,
             "line_227x128_edit_to_first_image_server_s": None,
             "gate_reimage_after_render_page_s": 0.2,
             "gate_reimage_after_render_server_s": None, "filter_switch_page_s": 1.0,
             "stop_during_steady_state_image_page_s": 0.2,
             "edit_during_steady_state_image_to_first_image_page_s": None}
    print("issue #34 latencies (page clock; headless chromium):")
    for k, goal in goals.items():
        if r.get(k):
            print(f"  {k}: {_fmt(r[k])}" + (f"   goal <= {goal} s" if goal else ""))
        elif k in r:
            print(f"  {k}: not measurable (no cancellable imaging on this page)")


def _issue34_main(args) -> int:
    import dataclasses as dc

    from studio_helpers import make_driver, wait_for

    from refnlos import api
    from refnlos.studio import StudioServer

    line = api.load_scene("Line")
    line = line.replace(reconstruction=dc.replace(line.reconstruction, resolution=(227, 128)))
    srv = StudioServer(line, "127.0.0.1", 0).start()
    d = make_driver()
    res = {"loadavg_start": _loadavg()}
    try:
        d.get(srv.url)
        wait_for(lambda: d.execute_script("return studio.frames >= 3"), 120, "first frames")
        res.update(issue34(d, srv, args.reps))
        res["browser_errors"] = [l["message"] for l in d.get_log("browser")
                                 if l["level"] == "SEVERE"]
    finally:
        d.quit()
        srv.stop()
    res["loadavg_end"] = _loadavg()
    _print34(res)
    print(f"  load average (1, 5, 15 min) at start {res['loadavg_start']}, at end "
          f"{res['loadavg_end']} (2 cores)")
    if res["browser_errors"]:
        print("  browser errors:", res["browser_errors"])
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
