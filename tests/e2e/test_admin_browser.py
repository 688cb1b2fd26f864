"""The operator's view in a real browser: Debian's headless Chromium (Selenium, fresh profile, no
background networking) on the admin while a real sim episode runs through real inference,
safeguard (Redis store) and admin processes with the shipped pick_place/act model.

It sees the session appear, its plot gain points, an alarm marker (named by its detector) and a
respawn marker after the cube is knocked off, the session move to the history when it closes (and
its episode page draw the same markers), and /docs render from local assets only.
"""

from __future__ import annotations

import json
import sys
from contextlib import ExitStack
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
from viewstack import headless_chromium, start_stack

WAIT_S = 300  # generous: a loaded 2-core machine runs five of these at once


@pytest.fixture(scope="module")
def view(tmp_path_factory):
    root = tmp_path_factory.mktemp("view")
    with ExitStack() as exits:
        stack = start_stack(root, exits)
        driver = headless_chromium(exits)
        yield stack, driver, root


def wait_for(driver, what, predicate, timeout_s=WAIT_S):
    from selenium.common.exceptions import StaleElementReferenceException, TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    # The live list is redrawn on every message: an element read mid-redraw is retried.
    wait = WebDriverWait(
        driver, timeout_s, poll_frequency=0.2, ignored_exceptions=(StaleElementReferenceException,)
    )
    try:
        return wait.until(lambda d: predicate(d))
    except TimeoutException:
        raise AssertionError(f"the page never showed {what}") from None


def points(driver, plot_id="tide-plot") -> int:
    return int(driver.find_element("id", plot_id).get_attribute("data-points") or 0)


def markers(driver, css):
    return driver.execute_script(
        "return [...document.querySelectorAll(arguments[0])].map(g => ({step: Number(g.dataset.step),"
        " detector: g.dataset.detector, label: g.textContent}))",
        css,
    )


@pytest.mark.timeout(1200)
def test_live_view_follows_a_disturbed_episode_into_the_history(view):
    stack, driver, root = view
    driver.get(stack.admin_url + "/")
    wait_for(
        driver, "the live stream connecting", lambda d: d.find_element("id", "status").text.startswith("live")
    )
    client = stack.run_client(root / "run", robot_id="browser-arm")
    try:
        sid, text = wait_for(
            driver, "the session in the live list",
            lambda d: d.execute_script(
                "const r = document.querySelector('#live-sessions tbody tr[data-session-id]');"
                "return r ? [r.dataset.sessionId, r.textContent] : null"
            ),
        )  # fmt: skip
        assert "browser-arm" in text
        first = wait_for(driver, "the first points of the plot", lambda d: points(d) or None)
        wait_for(driver, "the plot gaining points", lambda d: points(d) > first)
        # The knock is detected, and the respawn drawn with its target and trajectory length.
        wait_for(driver, "a respawn marker", lambda d: markers(d, "#tide-plot g.marker.respawn"))
        alarms = markers(driver, "#tide-plot g.marker.alarm")
        assert alarms, "a respawn without its alarm marker"
        assert all(
            a["detector"] in ("change", "grip", "progress", "tide") or "+" in a["detector"] for a in alarms
        )
        assert markers(driver, "#sims-plot g.marker.respawn")
        legend = driver.find_element("id", "sims-plot").text
        assert "grasped_1" in legend  # slot lines carry their names
        assert "episode time (s)" in driver.find_element("id", "tide-plot").text
        assert driver.find_element("id", "decision").get_attribute("data-kind") in ("ACT", "RESPAWN", "HOLD")
        assert client.wait(timeout=WAIT_S * 2) == 0
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
    summary = json.loads((root / "run" / "summary.json").read_text())["episodes"][0]
    assert summary["perturbed_at_step"] is not None
    assert summary["respawns"] >= 1
    respawns = markers(driver, "#tide-plot g.marker.respawn")
    assert respawns[0]["step"] >= summary["perturbed_at_step"]  # the change score can see the knock at once
    assert "start" in respawns[0]["label"]
    assert "steps" in respawns[0]["label"]

    # The session closes: the live view says so and links to the history, which lists it.
    link = wait_for(
        driver, "the session closed note", lambda d: d.find_element("id", "closed").is_displayed() and d.find_element("id", "closed-link")
    )  # fmt: skip
    assert link.get_attribute("href").endswith(f"/history/{sid}")
    wait_for(driver, "the session leaving the live list",
             lambda d: not d.find_elements("css selector", f'#live-sessions tr[data-session-id="{sid}"]'))  # fmt: skip
    driver.get(stack.admin_url + "/history")
    wait_for(
        driver,
        "the session in the history",
        lambda d: d.find_elements("css selector", f'#history tr[data-session-id="{sid}"]'),
    )
    driver.get(f"{stack.admin_url}/history/{sid}")
    wait_for(
        driver, "the episode's events", lambda d: d.find_elements("css selector", "#events tr.event-respawn")
    )
    assert points(driver) == summary["steps"]
    assert markers(driver, "#tide-plot g.marker.respawn")[0]["step"] == respawns[0]["step"]
    # An operator labels the episode (the admin here takes writes without a token).
    driver.find_element("id", "mark-success").click()
    wait_for(driver, "the label", lambda d: d.find_element("id", "label").text == "success")
    driver.get(stack.admin_url + "/history?outcome=success")
    wait_for(driver, "the labelled session under its outcome",
             lambda d: d.find_elements("css selector", f'#history tr[data-session-id="{sid}"]'))  # fmt: skip
    errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == [], errors

    # /docs renders with the vendored Swagger UI: every resource came from the admin itself.
    driver.get(stack.admin_url + "/docs")
    wait_for(driver, "the Swagger UI title", lambda d: "Rewind admin" in d.find_element("tag name", "body").text
             and d.find_elements("css selector", ".swagger-ui .opblock"))  # fmt: skip
    loaded = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    assert loaded
    assert all(u.startswith(stack.admin_url) for u in loaded), loaded
