"""Helpers of the studio tests and benchmark: headless Debian chromium, waiting."""
from __future__ import annotations

import shutil
import time

import pytest


def chromium_paths():
    """(browser, driver) executables of Debian's chromium + chromium-driver, or None."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    return (browser, driver) if browser and driver else None


@pytest.fixture(scope="module")
def line_server():
    """A studio server of the built-in Line at 256 × 144 on a free loopback port (one per test
    module; the browser tests of the defects and of the pictures share it)."""
    import dataclasses

    from refnlos import api
    from refnlos.studio import StudioServer

    line = api.load_scene("Line")
    line = line.replace(reconstruction=dataclasses.replace(line.reconstruction,
                                                           resolution=(256, 144)))
    srv = StudioServer(line, "127.0.0.1", 0).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def browser():
    """One headless chromium per test module (:func:`make_driver`)."""
    d = make_driver()
    yield d
    d.quit()


def make_driver(width=1500, height=1100):
    paths = chromium_paths()
    if paths is None:
        pytest.skip("needs Debian's chromium and chromium-driver (apt install chromium "
                    "chromium-driver)")
    pytest.importorskip("selenium")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = paths[0]
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
              f"--window-size={width},{height}", "--disable-extensions",
              "--no-first-run", "--disable-background-networking"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(paths[1]), options=opts)


def wait_for(pred, timeout=60.0, what="condition"):
    t0 = time.monotonic()
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)
