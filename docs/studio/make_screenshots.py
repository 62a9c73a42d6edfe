"""Screenshots of the studio in headless chromium (Debian's chromium + chromium-driver).

    python3 docs/studio/make_screenshots.py        # writes docs/studio/*.png

Renders on the local CPU (a few seconds per view).
"""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "studio"))

from studio_helpers import make_driver, wait_for  # noqa: E402

from refnlos import api  # noqa: E402
from refnlos.studio import StudioServer  # noqa: E402

OUT = Path(__file__).resolve().parent


def wait_samples(d, n, timeout=120):
    wait_for(lambda: d.execute_script(
        "const h = studio.lastFrame && studio.lastFrame.header;"
        f"return h && h.seq === studio.seq && h.samples >= {n};"), timeout, f"{n} paths")


def main() -> int:
    from selenium.webdriver.support.ui import Select

    bunny = api.load_scene("Bunny")
    bunny = bunny.replace(reconstruction=dataclasses.replace(
        bunny.reconstruction, resolution=(455, 256), extent=(-0.2, 1.4, -0.6, 0.6)))
    srv = StudioServer(bunny, "127.0.0.1", 0).start()
    d = make_driver(1320, 1290)
    try:
        d.get(srv.url)
        wait_samples(d, 300_000)
        # the Bunny with the fluence under the schematic and its true geometry over the
        # reconstruction (metre axes, colour bar with quantity and unit, wall / SPADs / laser
        # spot, the mirror region behind the wall hatched)
        d.find_element("id", "fluence").click()
        d.find_element("id", "overlay").click()
        wait_for(lambda: d.execute_script(
            "return !!studio.fluenceURL && !!(studio.plot.recon && "
            "studio.plot.recon.overlay.geometry)"), 60, "fluence and overlay")
        time.sleep(1.5)
        d.save_screenshot(str(OUT / "studio_bunny.png"))
        print("wrote", OUT / "studio_bunny.png")
        # a signed image: the Laplacian filter on the diverging map centred on zero (√ tone)
        Select(d.find_element("id", "tone")).select_by_visible_text("sqrt")
        Select(d.find_element("css selector", "[data-path='reconstruction.filter']")) \
            .select_by_visible_text("laplacian")
        wait_for(lambda: d.execute_script(
            "return studio.plot.recon && studio.plot.recon.cmap === 'RdBu_r'"), 30, "laplacian")
        time.sleep(1.0)
        d.save_screenshot(str(OUT / "studio_signed.png"))
        print("wrote", OUT / "studio_signed.png")
        Select(d.find_element("id", "tone")).select_by_visible_text("linear")
        # editing: select a shape of the Line scene, add a mirror box, time-gated camera, phase
        Select(d.find_element("id", "builtin")).select_by_visible_text("Three segments")
        wait_for(lambda: d.execute_script("return studio.scene.name") == "Three segments", 30,
                 "scene")
        d.find_element("css selector", "[data-add='box']").click()
        Select(d.find_element("id", "mat-type")).select_by_value("mirror")
        Select(d.find_element("css selector", "[data-path='reconstruction.camera']")) \
            .select_by_visible_text("time-gated")
        d.execute_script("const g = document.getElementById('gate'); g.value = 2.4;"
                         "g.dispatchEvent(new Event('input'));")
        Select(d.find_element("id", "tone")).select_by_visible_text("sqrt")
        wait_samples(d, 100_000)
        time.sleep(1.0)
        d.save_screenshot(str(OUT / "studio_editing.png"))
        print("wrote", OUT / "studio_editing.png")
        Select(d.find_element("id", "show")).select_by_value("phase")
        wait_for(lambda: d.execute_script("return !!studio.lastFrame.arrays.phase && "
                                          "studio.plot.recon.part === 'phase'"), 30, "phase")
        time.sleep(0.5)
        d.save_screenshot(str(OUT / "studio_phase.png"))
        print("wrote", OUT / "studio_phase.png")
        # a scene without a relay wall: its fluence only (capture and reconstruction hidden)
        Select(d.find_element("id", "builtin")).select_by_visible_text("Lenses")
        wait_for(lambda: d.execute_script(
            "return studio.scene.name === 'Lenses' && studio.lastFrame.header.seq === studio.seq"
            " && studio.lastFrame.header.fluence_rounds >= 3"), 120, "Lenses fluence")
        time.sleep(0.5)
        d.save_screenshot(str(OUT / "studio_lenses.png"))
        print("wrote", OUT / "studio_lenses.png")
        logs = [l for l in d.get_log("browser") if l["level"] == "SEVERE"]
        for l in logs:
            print("browser:", l["message"])
    finally:
        d.quit()
        srv.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
