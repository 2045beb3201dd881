"""The Gradio demo (src/demo.py), driven in a real headless Chromium with Playwright: upload an
image, type a sentence, submit, and get the overlay and the JSON back. Skipped, with the reason,
where there is no Chromium (CI installs Debian's)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from conftest import ROOT, free_port, perturbed

from groundgrasp import create_model

SCREENSHOTS = ROOT / "logs" / "test-artifacts"


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None




def _start_demo(args: list[str]) -> tuple[subprocess.Popen, str]:
    import httpx

    port = free_port()
    proc = subprocess.Popen([sys.executable, str(ROOT / "src" / "demo.py"), f"port={port}", *args],
                            env={**os.environ, "GRADIO_ANALYTICS_ENABLED": "False", "PYTHONWARNINGS": "ignore"},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    for _ in range(360):
        if proc.poll() is not None:
            raise RuntimeError(f"demo.py exited: {proc.stdout.read()[-3000:]}")
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            time.sleep(0.5)
    proc.kill()
    raise RuntimeError("demo.py did not come up within 180 s")


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    """A tiny ETRG-A without depth (mask and grasps from the image alone)."""
    model = perturbed(create_model("rgs", "tiny", depth=False, image_size=128, dim=64, decoder_ffn_dim=64))
    return model.save_pretrained(tmp_path_factory.mktemp("demo") / "tiny_rgs")


def test_demo_without_a_model_says_how_to_get_one():
    import httpx

    proc, url = _start_demo(["examples=false"])
    try:
        config = httpx.get(url + "/config", timeout=10).text
        assert "No model loaded" in config and "experiment=quickstart_rgs" in config
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_demo_in_a_real_browser(artifact, tmp_path):
    chromium = _chromium()
    if chromium is None:
        pytest.skip("no Chromium on this machine (Debian: apt-get install chromium); .ci/run installs it")
    playwright = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[dev]')")
    image = tmp_path / "scene.png"
    rng = np.random.default_rng(0)
    cv2.imwrite(str(image), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    proc, url = _start_demo([f"ckpt={artifact}", f"examples_dir={tmp_path / 'examples'}"])  # renders 3 scenes
    try:
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox", "--disable-gpu"])
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(url, wait_until="networkidle")
            # Gradio renders after its scripts run: "networkidle" can still see its "Loading..." page (seen in CI)
            page.wait_for_selector("text=synthetic OCID-VLG examples", timeout=60_000)  # the bundled examples are offered
            page.set_input_files("#image input[type=file]", str(image))
            page.wait_for_selector("#image img", timeout=30_000)  # the upload's preview
            page.fill("#text textarea", "the red mug on the left")
            page.click("#submit")
            page.wait_for_function("() => (document.querySelector('#result')?.innerText || '').includes('mask_area')",
                                   timeout=120_000)
            result = page.inner_text("#result")
            assert '"grasps"' in result and '"mask_area"' in result and "the red mug on the left" in result
            assert page.locator("#overlay img").first.get_attribute("src")  # the overlay came back
            SCREENSHOTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(SCREENSHOTS / "demo.png"), full_page=True)
            browser.close()
        assert (SCREENSHOTS / "demo.png").stat().st_size > 10_000
    finally:
        proc.terminate()
        proc.wait(timeout=30)

