"""The steering page in a real headless Chromium, on the shipped maze DP.

Starts ``python -m itps_jax.app``, sets a start, sketches along a corridor with SS chosen and
reads from the page that the steered batch was drawn and that its mean cost is below the
unconditional samples'; then runs it live (closed-loop, replanning) and sketches mid-run, and reads
that the sketch steered the next plan. Saves a screenshot (its path is printed; run with ``-s``).
"""

import pytest

pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
pytest.importorskip("fastapi", reason="the app extra (fastapi) is not installed")
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

from app_browser import needs_chromium  # noqa: E402  (tests/app_browser.py; fixtures: app_page)

pytestmark = [needs_chromium, pytest.mark.slow]  # a browser run
APP_SCENE = "maze2d"  # what the app_page fixture serves

START = (3.0, 1.0)  # west end of the corridor along row 3
# East along row 3, then north up column 4 (a hand's stroke: a few mouse events per cell).
SKETCH = [(3.0, 1.0 + 0.25 * i) for i in range(1, 13)] + [(3.0 - 0.25 * i, 4.0) for i in range(1, 7)]


def canvas_offset(driver, canvas, p):
    """Offset from the canvas centre (Selenium's origin) of maze point p, in CSS pixels."""
    w, h, cols, rows = driver.execute_script(
        "const r = arguments[0].getBoundingClientRect(); return [r.width, r.height, itps.scene.size[0], itps.scene.size[1]];",
        canvas)
    return round((p[1] + 0.5) * w / cols - w / 2), round((p[0] + 0.5) * h / rows - h / 2)


def test_sketch_with_ss_is_drawn_and_beats_unconditional(app_page, tmp_path):
    url, log, d = app_page
    d.get(url)
    WebDriverWait(d, 30).until(lambda d: d.execute_script("return document.body.dataset.ready === '1'"))
    canvas = d.find_element(By.ID, "scene")
    d.find_element(By.CSS_SELECTOR, "#method option[value='ss']").click()

    # A start inside a wall is refused in the status line.
    ActionChains(d).move_to_element_with_offset(canvas, *canvas_offset(d, canvas, (0.0, 0.0))).click().perform()
    WebDriverWait(d, 120).until(lambda d: "inside a wall" in d.find_element(By.ID, "status").text)
    assert "error" in d.find_element(By.ID, "status").get_attribute("class")
    assert d.execute_script("return itps.start") is None

    ActionChains(d).move_to_element_with_offset(canvas, *canvas_offset(d, canvas, START)).click().perform()
    WebDriverWait(d, 120).until(lambda d: d.execute_script("return itps.unconditional !== null"))
    assert d.execute_script("return itps.drawn") == 32

    chain = ActionChains(d).move_to_element_with_offset(canvas, *canvas_offset(d, canvas, START)).click_and_hold()
    for p in SKETCH:
        chain.move_to_element_with_offset(canvas, *canvas_offset(d, canvas, p))
    chain.release().perform()
    WebDriverWait(d, 120).until(
        lambda d: d.execute_script("return itps.lastInfo && itps.lastInfo.kind === 'sketch'"))
    info = d.execute_script("return itps.lastInfo")
    status = d.find_element(By.ID, "status")
    assert "error" not in status.get_attribute("class"), status.text
    assert info["method"] == "ss" and info["methods"] == ["ss"]
    assert info["drawn"] == 32 and d.execute_script("return document.body.dataset.drawn") == "32"
    cost = float(d.find_element(By.ID, "cost").text)
    unconditional = float(d.find_element(By.ID, "uncond-cost").text)
    assert cost < unconditional, (cost, unconditional)
    assert info["mean_cost"] < info["unconditional_cost"]
    # The page compares the sketch's length with how far the policy's plans travel (a long sketch
    # is squeezed into one plan, and the status says so when it is more than twice as long).
    reach = d.execute_script("return itps.reach")
    assert reach["sketch"] == pytest.approx(4.5, abs=0.3) and 0 < reach["plans"] < 10, reach
    assert ("travel about" in status.text) == (reach["sketch"] > 2 * reach["plans"]), status.text
    shot = tmp_path / "app_ss.png"
    d.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000

    # Live: the policy runs closed-loop from the agent; a sketch drawn meanwhile steers the next plan.
    d.find_element(By.ID, "live").click()
    WebDriverWait(d, 300).until(lambda d: d.execute_script("return itps.liveInfo && itps.liveInfo.plans >= 1"))
    chain = ActionChains(d).move_to_element_with_offset(canvas, *canvas_offset(d, canvas, START)).click_and_hold()
    for p in SKETCH:
        chain.move_to_element_with_offset(canvas, *canvas_offset(d, canvas, p))
    chain.release().perform()
    WebDriverWait(d, 300).until(lambda d: d.execute_script(
        "return itps.liveSteps.some((s) => s.kind === 'sketch') && itps.liveInfo.plans >= 2"))
    d.find_element(By.ID, "live").click()
    WebDriverWait(d, 120).until(lambda d: d.execute_script("return !itps.living"))
    steps = d.execute_script("return itps.liveSteps")
    live = d.execute_script("return itps.liveInfo")
    sketched = [s for s in steps if s["kind"] == "sketch"]
    assert len(sketched) == 1 and sketched[0]["method"] == "ss", steps       # it steered one plan, the next
    assert sketched[0]["cost"] < sketched[0]["unconditional_cost"], sketched  # toward the sketch
    assert steps[0]["kind"] == "none" and live["hz"] > 0 and "Hz" in d.find_element(By.ID, "live-rate").text
    assert d.execute_script("return itps.start") == pytest.approx(steps[-1]["start"])
    print(f"\nlive: {live['plans']} plans at {live['hz']:.2f} Hz ({steps[-1]['step_ms']:.0f} ms a step)")

    # Follow the pointer: hovering (no button) over the maze makes the pointer the live run's point goal.
    d.find_element(By.ID, "follow").click()
    d.find_element(By.ID, "live").click()
    ActionChains(d).move_to_element_with_offset(canvas, *canvas_offset(d, canvas, SKETCH[-1])).perform()
    WebDriverWait(d, 300).until(lambda d: d.execute_script("return itps.liveSteps.some((s) => s.kind === 'point')"))
    d.find_element(By.ID, "live").click()
    WebDriverWait(d, 120).until(lambda d: d.execute_script("return !itps.living"))
    pointed = [s for s in d.execute_script("return itps.liveSteps") if s["kind"] == "point"]
    assert pointed and all(s["cost"] < s["unconditional_cost"] for s in pointed), pointed
    print(f"\nscreenshot: {shot}\nround trip mouse-up -> drawn: {info['rtt']:.0f} ms "
          f"(server {d.find_element(By.ID, 'server-ms').text}); SS cost {cost:.3f} vs unconditional {unconditional:.3f}")
    print("".join(log))
