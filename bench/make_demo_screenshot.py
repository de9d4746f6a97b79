"""docs/demo.png: a screenshot of `physdepth demo` taken with headless Chromium (Debian's
chromium + chromium-driver, Selenium), the browser the demo's test uses.

Starts the demo as `physdepth demo [--checkpoint RUN]` would (without one: runs/physdepth, else
the shipped model physdepth-lite-synth), analyses the built-in night sample in the
Image tab, moves the fog slider in the Fog lab, and saves both tabs stacked into one PNG.

    python bench/make_demo_screenshot.py [--checkpoint RUN] [--out docs/demo.png] [--beta 0.03]
"""
from __future__ import annotations

import argparse
import io
import re
import shutil
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", default=[])
    ap.add_argument("--out", default="docs/demo.png")
    ap.add_argument("--beta", type=float, default=0.03)
    args = ap.parse_args()
    from PIL import Image
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    from physdepth.demo.app import launch
    from physdepth.demo.core import resolve_models
    models, notice = resolve_models(args.checkpoint, device="cpu")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    demo = launch(models, notice, "127.0.0.1", port, block=False)
    opts = Options()
    opts.binary_location = shutil.which("chromium") or shutil.which("chromium-browser")
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1300,1250"):
        opts.add_argument(a)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
    wait = WebDriverWait(driver, 120)
    shots = []
    try:
        driver.get(f"http://127.0.0.1:{port}/")
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#sample-pick input[value=night]"))
        driver.find_element(By.CSS_SELECTOR, "#sample-pick input[value=night]").click()
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#depth-0 img"))
        time.sleep(1.5)
        shots.append(Image.open(io.BytesIO(driver.get_screenshot_as_png())))
        driver.find_element(By.CSS_SELECTOR, "button[role=tab][data-tab-id=fog]").click()
        slider = wait.until(lambda d: d.find_element(By.CSS_SELECTOR, "#beta input[type=range]"))
        for beta in (0.01, 0.02, args.beta):   # 0 is the start value: setting it fires no change
            driver.execute_script("const e = arguments[0]; e.value = arguments[1];"
                                  "e.dispatchEvent(new Event('input', {bubbles: true}));"
                                  "e.dispatchEvent(new Event('change', {bubbles: true}));", slider, str(beta))
            wait.until(lambda d: re.search(rf"β = {beta:.3f}", d.find_element(By.ID, "absrel-readout").text))
        time.sleep(1.5)
        driver.execute_script("window.scrollTo(0, 0)")
        shots.append(Image.open(io.BytesIO(driver.get_screenshot_as_png())))
    finally:
        driver.quit()
        demo.close()
    w = max(s.width for s in shots)
    sheet = Image.new("RGB", (w, sum(s.height for s in shots)), "white")
    y = 0
    for s in shots:
        sheet.paste(s.convert("RGB"), (0, y))
        y += s.height
    sheet = sheet.resize((sheet.width * 2 // 3, sheet.height * 2 // 3), Image.LANCZOS)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out, optimize=True)
    print(f"wrote {args.out} ({sheet.width}x{sheet.height})")


if __name__ == "__main__":
    main()
