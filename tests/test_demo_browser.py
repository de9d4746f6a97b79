"""The demo in a real browser: `physdepth.demo.app.launch` serves on a free 127.0.0.1 port and
headless Chromium (Debian's chromium + chromium-driver, driven by Selenium) uploads an image,
moves the β slider and uploads a corrupt file, checking what the page shows.

Skips (with the reason) when gradio, selenium or chromium / chromedriver are missing; `.ci/run`
installs them. docs/demo.png is made with the same browser by bench/make_demo_screenshot.py."""
from __future__ import annotations

import os
import re
import shutil
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image



@pytest.fixture(scope="module", autouse=True)
def _gradio():
    """gradio is imported when this module's tests run, not when it is collected: every xdist
    worker collects every module, and importing gradio alone takes ~9 s of CPU."""
    pytest.importorskip("gradio", reason="gradio not installed (pip install -e '.[demo]')")


webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed (pip install -e '.[demo]')")

from physdepth.demo import core  # noqa: E402
from physdepth.runtime.base import PredictorBase  # noqa: E402

CHROMIUM = next((p for p in (shutil.which("chromium"), shutil.which("chromium-browser"),
                             shutil.which("google-chrome")) if p), None)
DRIVER = shutil.which("chromedriver")
if not (CHROMIUM and DRIVER):
    pytest.skip("chromium / chromedriver not found (apt-get install chromium chromium-driver)",
                allow_module_level=True)

from selenium.webdriver.chrome.options import Options  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

SAMPLE = (64, 192)
TIMEOUT = 30


class BrightnessDepth(PredictorBase):
    """A stand-in second model whose depth follows brightness, so fog visibly changes its error
    (an untrained network barely reacts to fog)."""
    name, metric, input_size = "brightness heuristic", True, (32, 96)

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        return 2.0 + 60.0 * (1.0 - images.mean(1, keepdim=True))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    from physdepth.demo.app import launch
    torch.set_num_threads(1)
    models = [core.untrained_model(64, 96), core.DemoModel(BrightnessDepth(), "brightness heuristic (test stand-in)")]
    port = _free_port()
    demo = launch(models, "Test page: an **untrained** model and a brightness heuristic.", "127.0.0.1", port,
                  block=False, sample_size=SAMPLE, max_video_frames=5)
    opts = Options()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1500", "--disable-extensions"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    try:
        driver.get(f"http://127.0.0.1:{port}/")
        WebDriverWait(driver, TIMEOUT).until(lambda d: d.find_elements(By.CSS_SELECTOR, "#upload input[type=file]"))
        yield driver, tmp_path_factory.mktemp("uploads")
    finally:
        driver.quit()
        demo.close()


def _text(driver, elem_id: str) -> str:
    found = driver.find_elements(By.ID, elem_id)
    return found[0].text if found else ""


def _wait_text(driver, elem_id: str, pattern: str) -> str:
    WebDriverWait(driver, TIMEOUT).until(lambda d: re.search(pattern, _text(d, elem_id)))
    return _text(driver, elem_id)


def _image_src(driver, elem_id: str) -> str:
    imgs = driver.find_elements(By.CSS_SELECTOR, f"#{elem_id} img")
    return (imgs[0].get_attribute("src") or "") if imgs else ""


def _upload(driver, path: Path) -> None:
    driver.find_element(By.CSS_SELECTOR, "#upload input[type=file]").send_keys(str(path))


def _clear_upload(driver) -> None:
    buttons = driver.find_elements(By.CSS_SELECTOR, "#upload button[aria-label='Clear'], #upload button[title='Clear']")
    if buttons:
        buttons[0].click()
        time.sleep(0.5)


def _set_beta(driver, value: float) -> None:
    """Move the slider's range input to `value` in one step, as a drag that ends there does."""
    slider = driver.find_element(By.CSS_SELECTOR, "#beta input[type=range]")
    driver.execute_script(
        "const e = arguments[0]; e.value = arguments[1];"
        "e.dispatchEvent(new Event('input', {bubbles: true}));"
        "e.dispatchEvent(new Event('change', {bubbles: true}));"
        "e.dispatchEvent(new PointerEvent('pointerup', {bubbles: true}));", slider, str(value))


def test_upload_shows_depth_and_physics(page):
    driver, tmp = page
    rng = np.random.default_rng(0)
    y = np.linspace(0, 1, 150)[:, None, None]
    photo = (np.clip(0.2 + 0.6 * y + 0.1 * rng.random((150, 260, 3)), 0, 1) * 255).astype(np.uint8)
    Image.fromarray(photo).save(tmp / "street.png")
    _upload(driver, tmp / "street.png")
    status = _wait_text(driver, "image-status", r"upload street\.png")
    assert "260×150" in status and "Error" not in status
    WebDriverWait(driver, TIMEOUT).until(lambda d: _image_src(d, "depth-0") and _image_src(d, "depth-1"))
    assert _image_src(driver, "physics-0")              # the PPM model shows its d_R map
    links = [a.get_attribute("href") or "" for a in driver.find_elements(By.CSS_SELECTOR, "#files-0 a")]
    for suffix in ("_depth.npy", "_depth16.png", ".ply"):
        assert any(link.split("?")[0].endswith(suffix) for link in links), (suffix, links)


def test_corrupt_upload_shows_the_error(page):
    driver, tmp = page
    bad = tmp / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(300))     # a PNG signature, then garbage
    _clear_upload(driver)
    _upload(driver, bad)
    status = _wait_text(driver, "image-status", r"Error")
    assert "broken.png" in status and "cannot decode" in status, status
    assert "Traceback" not in driver.page_source
    # The server keeps serving: the next test drives the fog lab on the same page.


def test_beta_slider_changes_the_absrel_readout_after_a_bad_upload(page):
    driver, _ = page
    driver.find_element(By.CSS_SELECTOR, "button[role=tab][data-tab-id=fog]").click()
    WebDriverWait(driver, TIMEOUT).until(lambda d: d.find_elements(By.CSS_SELECTOR, "#beta input[type=range]"))
    readings = {}
    for beta in (0.01, 0.05):
        _set_beta(driver, beta)
        text = _wait_text(driver, "absrel-readout", rf"β = {beta:.3f} /m")
        values = re.findall(r"brightness heuristic \(test stand-in\): ([0-9.]+)", text)
        assert values, text
        readings[beta] = float(values[0])
        assert "ground truth" in text
    assert abs(readings[0.05] - readings[0.01]) > 1e-3, readings
    assert _image_src(driver, "fogged") and _image_src(driver, "fog-depth-0") and _image_src(driver, "curve")
    assert "ground-truth" in _text(driver, "fog-note")
