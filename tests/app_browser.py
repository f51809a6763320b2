"""What the browser tests of the steering app share: the Chromium, its skip rule, the served app.

Import after ``pytest.importorskip("selenium.webdriver")`` and ``pytest.importorskip("fastapi")``.
"""

import os
import queue
import shutil
import subprocess
import sys
import threading

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
DRIVER = shutil.which("chromedriver")
needs_chromium = pytest.mark.skipif(
    not (CHROMIUM and DRIVER), reason="needs chromium and chromedriver (apt-get install chromium chromium-driver)")


def serve_app(scene: str, tmp_path):
    """Runs ``python -m itps_jax.app --scene SCENE`` on a free port; yields ``(url, log lines)``."""
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "itps_jax.app", "--scene", scene, "--port", "0",
         "--trials-dir", str(tmp_path / "trials"), "--precompile", "rs,ss"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines: "queue.Queue[str]" = queue.Queue()
    log = []

    def drain():
        for line in proc.stdout:
            log.append(line)
            lines.put(line)
        lines.put("")

    threading.Thread(target=drain, daemon=True).start()
    url = None
    while url is None:
        try:
            line = lines.get(timeout=120)
        except queue.Empty:
            break
        if not line:
            break
        if " at http://" in line:
            url = line.rsplit(" at ", 1)[1].strip()
    try:
        assert url, "the app printed no URL:\n" + "".join(log)
        assert url.startswith("http://127.0.0.1:"), url  # localhost unless --host says otherwise
        yield url, log
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def chromium():
    """Yields a headless Chromium driver, quit afterwards."""
    opts = Options()
    opts.binary_location = CHROMIUM
    # SwiftShader gives the 3-D view its WebGL without a GPU.
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--enable-unsafe-swiftshader", "--window-size=1000,1300", "--hide-scrollbars"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    try:
        yield driver
    finally:
        driver.quit()
