"""The web view in a real headless Chromium, driven over the DevTools protocol.

The page is fed by a synthetic deployment on a MemoryNetwork (``test_viewer_web``): the page
must load without console errors, the canvas must show the map (pixels of the unsafe band are
red, of the safe area green), a robot marker must move between two screenshots, an obstacle
added over the bus must appear, clicks must publish goals and boxes, a layer switch must redraw,
and a viewer without operator rights must show why a click was refused.

Chromium comes from Debian's ``chromium`` package (``.ci/ensure_chromium`` installs it where
root and apt allow). Without one, every test here is skipped with the reason in the skip line.
"""

from __future__ import annotations

import io
import json
import time

import numpy as np
import pytest

from ccd_server.viewer.web_browser import find_chromium

CHROMIUM, WHY_NOT = find_chromium()
if CHROMIUM is None:
    pytest.skip(f"BROWSER TEST SKIPPED: {WHY_NOT}", allow_module_level=True)
try:
    import websockets.sync.client  # noqa: F401 - the CDP client needs it
    from PIL import Image
except ImportError as err:
    pytest.skip(f"BROWSER TEST SKIPPED: {err} (install the test extra)", allow_module_level=True)

from test_viewer_web import SyntheticDeployment

from ccd_server.viewer.web_browser import HeadlessChromium

READY = ("window.viewerDebug && viewerDebug.image && viewerDebug.info && viewerDebug.info.area "
         "&& viewerDebug.robots.length > 0")


@pytest.fixture(scope="module")
def browser():
    with HeadlessChromium(CHROMIUM, width=1200, height=820) as b:
        yield b


@pytest.fixture
def deployment():
    d = SyntheticDeployment()
    d.sensors("node0", [(0.25 + 0.5 * i, 0.25) for i in range(10)])
    d.pose("r1", 2.0, 2.5, 0.0)
    d.settle()
    yield d
    d.close()


def open_page(browser: HeadlessChromium, d: SyntheticDeployment) -> None:
    browser.errors.clear()
    browser.goto(d.viewer.url)
    browser.wait_for(READY)


def shot(browser: HeadlessChromium) -> tuple[np.ndarray, dict]:
    """The canvas as an RGB array (after the page drew its latest state), and its box."""
    browser.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))", await_promise=True)
    box = browser.evaluate("(() => { const r = document.getElementById('map').getBoundingClientRect();"
                           " return {x: r.left, y: r.top, w: r.width, h: r.height}; })()")
    png = browser.screenshot((box["x"], box["y"], box["w"], box["h"]))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int), box


def at(img: np.ndarray, box: dict, x_m: float, y_m: float, area_m: float = 5.0) -> np.ndarray:
    """The pixel of the canvas screenshot at world point (x_m, y_m)."""
    col = int(x_m / area_m * box["w"])
    row = int((area_m - y_m) / area_m * box["h"])
    return img[min(row, img.shape[0] - 1), min(col, img.shape[1] - 1)]


def client_xy(box: dict, x_m: float, y_m: float, area_m: float = 5.0) -> tuple[float, float]:
    return box["x"] + x_m / area_m * box["w"], box["y"] + (area_m - y_m) / area_m * box["h"]


def test_the_page_loads_and_shows_the_map_without_console_errors(browser, deployment):
    open_page(browser, deployment)
    img, box = shot(browser)
    unsafe, safe = at(img, box, 0.5, 4.0), at(img, box, 4.0, 4.0)  # S = 0 band on the left quarter
    assert unsafe[0] > 120 and unsafe[1] < 60, f"unsafe band should be red, is {unsafe}"
    assert safe[1] > 120 and safe[0] < 90, f"safe area should be green, is {safe}"
    text = browser.evaluate("document.getElementById('status').innerText")
    assert "viewer map version" in text or "map version" in text
    assert browser.evaluate("document.getElementById('conn').textContent") == "live"
    assert browser.errors == []


def test_a_robot_marker_moves_between_two_screenshots(browser, deployment):
    d = deployment
    open_page(browser, d)
    before, box = shot(browser)
    d.pose("r1", 3.5, 1.0, 0.0)
    d.settle()
    browser.wait_for("viewerDebug.robots[0].x === 3.5")
    after, _ = shot(browser)
    # sample left of the centre: the heading line points right (theta = 0)
    old_b, old_a = at(before, box, 1.96, 2.5), at(after, box, 1.96, 2.5)
    new_b, new_a = at(before, box, 3.46, 1.0), at(after, box, 3.46, 1.0)
    assert np.abs(old_b - old_a).sum() > 100, "the old position did not change"
    assert np.abs(new_b - new_a).sum() > 100, "the new position did not change"
    assert np.abs(old_b - new_a).sum() < 30, "the marker at the new place is not the marker"
    assert np.abs(old_a - new_b).sum() < 30, "the old place should now show the map"
    assert browser.errors == []


def test_an_obstacle_added_over_the_bus_appears(browser, deployment):
    d = deployment
    open_page(browser, d)
    before, box = shot(browser)
    d.add_box("crate", (3.0, 3.0), (3.6, 3.4))
    d.settle()
    browser.wait_for("viewerDebug.obstacles.length === 1")
    after, _ = shot(browser)
    b, a = at(before, box, 3.3, 3.2), at(after, box, 3.3, 3.2)
    assert a[2] - b[2] > 40, f"no blue box at its centre: {b} -> {a}"
    outside_b, outside_a = at(before, box, 3.3, 2.6), at(after, box, 3.3, 2.6)
    assert np.abs(outside_b - outside_a).sum() < 10, "the box is drawn too large"
    assert browser.errors == []


def test_a_map_update_is_redrawn_and_a_layer_switch_restreams(browser, deployment):
    d = deployment
    open_page(browser, d)
    d.set_safe((80, 120, 140, 180), 0.0)  # a block of x 3.5..4.5 m, y 2..3 m turns unsafe
    d.settle()
    browser.wait_for("viewerDebug.mapVersion === 2")
    img, box = shot(browser)
    px = at(img, box, 4.0, 2.5)
    assert px[0] > 120 and px[1] < 60, f"the changed block should be red, is {px}"
    browser.evaluate("[...document.querySelectorAll('#layers button')].find(b => b.textContent === 'E').click()")
    browser.wait_for("viewerDebug.layer === 'E' && viewerDebug.image !== null && viewerDebug.mapVersion !== null")
    browser.wait_for("viewerDebug.events.map >= 2")
    img, box = shot(browser)
    dark, bright = at(img, box, 0.5, 4.0), at(img, box, 2.5, 4.0)  # E = 0.9 S
    assert dark.sum() < 120 and bright[0] > 200 and bright[1] > 180, (dark, bright)
    assert browser.errors == []


def test_clicks_send_a_goal_and_add_a_box(browser, deployment):
    d = deployment
    open_page(browser, d)
    _, box = shot(browser)
    browser.evaluate("document.querySelector('input[value=goal]').click()")
    browser.wait_for("document.getElementById('robot').value === 'r1'")
    browser.click(*client_xy(box, 4.0, 1.0))
    browser.wait_for("document.getElementById('message').textContent.includes('goal')")
    d.settle()
    assert len(d.goals) == 1 and d.goals[0][0] == "r1"
    goal = d.goals[0][1]
    assert abs(goal.x - 4.0) < 0.02 and abs(goal.y - 1.0) < 0.02
    browser.evaluate("document.querySelector('input[value=obstacle]').click()")
    browser.click(*client_xy(box, 2.5, 4.0))
    browser.wait_for("viewerDebug.obstacles.length === 1", timeout_s=10)
    cmd = d.commands[0]
    cx, cy = (cmd.shape.min[0] + cmd.shape.max[0]) / 2, (cmd.shape.min[1] + cmd.shape.max[1]) / 2
    assert abs(cx - 2.5) < 0.02 and abs(cy - 4.0) < 0.02
    img, _ = shot(browser)
    assert at(img, box, 2.5, 4.0)[2] > 100  # the box is drawn
    assert browser.errors == []


def test_a_viewer_without_operator_rights_shows_why_a_click_was_refused(browser):
    d = SyntheticDeployment(can_operate=False)
    try:
        d.pose("r1", 2.0, 2.5)
        d.settle()
        open_page(browser, d)
        assert "watching only" in browser.evaluate("document.getElementById('message').textContent")
        _, box = shot(browser)
        browser.evaluate("document.querySelector('input[value=obstacle]').click()")
        browser.click(*client_xy(box, 2.5, 2.5))
        text = browser.wait_for("(t => t.includes('refused') && t)(document.getElementById('message').textContent)")
        assert "403" in text and "operator" in text
        d.settle()
        assert d.commands == []
        # the browser logs the refused request itself; nothing else may be wrong
        assert [e for e in browser.errors if "403" not in e] == []
    finally:
        d.close()


def test_the_page_keeps_up_with_a_moving_robot(browser, deployment):
    """20 poses a second for two seconds: the page follows to the last one, no errors."""
    d = deployment
    open_page(browser, d)
    for k in range(40):
        d.pose("r1", 1.5 + k * 0.05, 2.0, 0.1 * k)
        time.sleep(0.05)
    d.settle()
    last = json.dumps(round(1.5 + 39 * 0.05, 3))
    browser.wait_for(f"viewerDebug.robots[0].x === {last}", timeout_s=5)
    assert browser.evaluate("viewerDebug.events.robots") >= 10
    assert browser.errors == []
