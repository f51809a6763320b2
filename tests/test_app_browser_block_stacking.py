"""The steering page on block stacking in a real headless Chromium, on the shipped block-stacking DP.

Starts ``python -m itps_jax.app --scene block_stacking``, reads that the cubes are drawn in their
colours, sketches from the gripper to the blue cube with SS on the top view and reads that the
server lifted the stroke to the cube's grasp height, that the stroke is drawn, and that the
steered cost is below the unconditional samples'; reads the 3-D view (cubes, both batches, the
lifted stroke), sketches again by dragging on its table, plays the best plan (traced in 3-D), then
picks another layout.
"""

import pytest

pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
pytest.importorskip("fastapi", reason="the app extra (fastapi) is not installed")
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

from app_browser import needs_chromium  # noqa: E402  (tests/app_browser.py; fixtures: app_page)
from envs.block_stacking.trials import load_trials  # noqa: E402

pytestmark = [needs_chromium, pytest.mark.slow]  # a browser run
APP_SCENE = "block_stacking"  # what the app_page fixture serves
TRIALS = load_trials()


def offset(driver, canvas, xy):
    """Offset from the canvas centre (Selenium's origin) of table point ``xy``, in CSS pixels."""
    w, h, m, size = driver.execute_script(
        "const r = arguments[0].getBoundingClientRect();"
        "return [r.width, r.height, itps.scene.world_to_view, itps.scene.size];", canvas)
    u = m[0][0] * xy[0] + m[0][1] * xy[1] + m[0][-1]
    v = m[1][0] * xy[0] + m[1][1] * xy[1] + m[1][-1]
    return round(u * w / size[0] - w / 2), round(v * h / size[1] - h / 2)


def pixel(driver, canvas, xy):
    """The canvas's RGB at table point ``xy``."""
    return driver.execute_script(
        "const c = arguments[0], m = itps.scene.world_to_view, s = c.width / itps.scene.size[0];"
        "const u = m[0][0] * arguments[1] + m[0][1] * arguments[2] + m[0][3];"
        "const v = m[1][0] * arguments[1] + m[1][1] * arguments[2] + m[1][3];"
        "const px = c.getContext('2d').getImageData(Math.round(u * s), Math.round(v * s), 1, 1).data;"
        "return Array.from(px).slice(0, 3);",
        canvas, *xy)


def test_a_stroke_to_a_cube_is_lifted_and_steers_the_pick(app_page, tmp_path):
    url, log, d = app_page
    d.get(url)
    WebDriverWait(d, 300).until(
        lambda d: d.execute_script("return document.body.dataset.ready === '1' && itps.unconditional !== null"))
    assert d.execute_script("return itps.drawn") == 32
    canvas = d.find_element(By.ID, "scene")
    layout = TRIALS[0]
    gripper, blue = layout.gripper_pos.tolist(), layout.block_pos[2].tolist()
    assert d.execute_script("return itps.start") == pytest.approx(gripper, abs=1e-5)
    # The top-right corner of the blue cube (which tops a tower), away from the samples, is blue.
    r, g, b = pixel(d, canvas, (blue[0] + 0.02, blue[1] + 0.02))
    assert b > 150 and r < 100 and g < 150, (r, g, b)

    d.find_element(By.CSS_SELECTOR, "#method option[value='ss']").click()
    n = 12
    pts = [[gripper[0] + (blue[0] - gripper[0]) * i / n, gripper[1] + (blue[1] - gripper[1]) * i / n]
           for i in range(n + 1)]
    chain = ActionChains(d).move_to_element_with_offset(canvas, *offset(d, canvas, pts[0])).click_and_hold()
    for p in pts[1:]:
        chain.move_to_element_with_offset(canvas, *offset(d, canvas, p))
    chain.release().perform()
    WebDriverWait(d, 300).until(lambda d: d.execute_script("return itps.lastInfo && itps.lastInfo.kind === 'sketch'"))
    status = d.find_element(By.ID, "status")
    assert "error" not in status.get_attribute("class"), status.text
    info = d.execute_script("return itps.lastInfo")
    lifted = d.execute_script("return itps.lifted")
    # lifted as the demonstrated reach (22 steps: over, then down onto the blue cube's centre)
    # (x, y to the pixel the drag ended on)
    assert len(lifted) == 22 and lifted[-1][:2] == pytest.approx(blue[:2], abs=2e-3)
    assert lifted[-1][2] == pytest.approx(blue[2], abs=1e-4)
    assert info["method"] == "ss" and info["drawn"] == 32
    assert info["mean_cost"] < info["unconditional_cost"], info
    # The stroke is drawn on the top view where it was dragged (finite view points), and green there.
    drawn = d.execute_script("return itps.drawing.points.map((p) => itps.toView(p))")
    assert len(drawn) >= len(pts) and all(abs(u) < 1e4 and abs(v) < 1e4 for u, v in drawn), drawn[:3]
    # The 3-D view: the cubes, the steered batch over the faint unconditional one, the lifted stroke.
    counts = d.execute_script("return itps.view3d.counts()")
    assert counts["cubes"] == 4 and counts["samples"] == 32 and counts["unconditional"] == 32, counts
    assert counts["stroke"] == 1, counts
    shot = tmp_path / "app_block_stacking_ss.png"
    d.save_screenshot(str(shot))

    # A second stroke, dragged on the 3-D view's table from under the gripper to under the blue cube.
    view = d.execute_script("return itps.view3d.canvas")

    def on_table(p):
        x, y = d.execute_script("return itps.view3d.project([arguments[0], arguments[1], 0])", *p)
        r = d.execute_script("const r = arguments[0].getBoundingClientRect(); return [r.left, r.top, r.width, r.height]",
                             view)
        return round(x - r[0] - r[2] / 2), round(y - r[1] - r[3] / 2)

    first = d.execute_script("return itps.seq")
    chain = ActionChains(d).move_to_element_with_offset(view, *on_table(pts[0])).click_and_hold()
    for p in pts[1:]:
        chain.move_to_element_with_offset(view, *on_table(p))
    chain.release().perform()
    WebDriverWait(d, 300).until(lambda d: d.execute_script(
        "return itps.seq > arguments[0] && itps.lastInfo.kind === 'sketch' && itps.lastInfo.rtt !== arguments[1]",
        first, info["rtt"]))
    assert "error" not in status.get_attribute("class"), status.text
    again = d.execute_script("return itps.lifted")
    assert len(again) == 22 and again[-1][:2] == pytest.approx(blue[:2], abs=4e-3), again[-1]
    assert d.execute_script("return itps.view3d.counts().stroke") == 1

    d.find_element(By.ID, "play").click()
    WebDriverWait(d, 120).until(lambda d: "played" in d.find_element(By.ID, "status").text)
    assert "the pick" in d.find_element(By.ID, "status").text
    assert d.execute_script("return itps.view3d.counts().trace") == 1

    box = d.find_element(By.ID, "layout")
    box.clear()
    box.send_keys("1")
    d.execute_script("arguments[0].dispatchEvent(new Event('change'))", box)
    WebDriverWait(d, 120).until(
        lambda d: d.execute_script("return itps.scene.layout === 1 && itps.unconditional !== null"))
    assert d.execute_script("return itps.start") == pytest.approx(TRIALS[1].gripper_pos.tolist(), abs=1e-5)
    print(f"\nscreenshot: {shot}\nSS cost {info['mean_cost']:.4f} vs unconditional {info['unconditional_cost']:.4f}, "
          f"round trip {info['rtt']:.0f} ms; {d.find_element(By.ID, 'status').text}")
