"""The review page in a real browser against a real service: served at /review/, the key
asked for once per tab, the tenant's sessions, a drive scrubbed frame by frame with its labels
drawn over the image (as the service labels them) and in the bird's-eye view, and the selected
car's crops."""

from __future__ import annotations

import httpx
import numpy as np

from tests.browser.conftest import MOVING, PARKED, SMALL_FRAMES, WITHOUT_IMAGE
from tests.browser.drive import car_id, served_labels
from tests.browser.review_page import drawn


def test_page_is_served(server):
    page = httpx.get(server.url + "/review/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert '<script type="module" src="app.js">' in page.text
    script = httpx.get(server.url + "/review/app.js")
    assert script.headers["content-type"].startswith(("text/javascript", "application/javascript"))
    assert httpx.get(server.url + "/review/nothing.js").status_code == 404


def test_key_once_then_sessions(review_page, small_session, api_b):
    other = api_b.post("/v1/sessions", json={"name": "tenant b's", "camera": {
        "K": [240.0, 0, 240, 0, 240, 80, 0, 0, 1], "width": 480, "height": 160}}).json()["id"]  # fmt: skip
    page = review_page
    page.page.goto(f"{page.base_url}/review/")
    page.page.fill("#api-key", "not-a-key")
    page.page.fill("#reviewer", "ana")
    page.page.click("#key-submit")
    page.page.wait_for_selector("body[data-state=key]")
    assert "refused the API key" in page.message()[0]
    page.open()
    assert page.page.locator(f"tr[data-session='{small_session}']").count() == 1
    assert page.page.locator(f"tr[data-session='{other}']").count() == 0  # another tenant's
    page.shot("sessions")
    page.page.reload()  # the key is kept for the tab
    page.wait_ready()
    assert page.page.is_hidden("#key-form")


def test_scrub_a_drive(review_page, api, small_session, small_drive):
    page = review_page.open()
    page.page.locator(f"tr[data-session='{small_session}'] button.open-session").click()
    page.wait_ready(small_session)
    assert page.frame() == 0
    page.page.wait_for_selector("#frame-image[href]")
    page.shot("frame-0")
    served = served_labels(api, small_session)
    for k in range(SMALL_FRAMES):
        shown = page.labels()
        assert page.frame() == k
        assert sorted(lab["car"] for lab in shown) == sorted(
            lab["track_id"] for lab in served[k]
        ), k
        for lab in shown:
            want = next(s for s in served[k] if s["track_id"] == lab["car"])
            np.testing.assert_allclose(lab["location"], want["location"], atol=2e-3)
        bev = page.page.eval_on_selector_all(
            "#bev-frame-cars .bev-car", "nodes => nodes.map(n => Number(n.dataset.car))"
        )
        assert sorted(bev) == sorted(lab["car"] for lab in shown)
        page.page.keyboard.press("ArrowRight" if k % 2 else "j")
    assert page.frame() == SMALL_FRAMES - 1
    page.page.keyboard.press("k")
    page.page.keyboard.press("ArrowLeft")
    assert page.frame() == SMALL_FRAMES - 3
    page.page.keyboard.press("Home")
    assert page.frame() == 0
    page.page.keyboard.press("Shift+ArrowRight")
    assert page.frame() == 10
    timings = page.page.evaluate("window.reviewTimings.frameChanges")
    assert len(timings) >= SMALL_FRAMES and max(timings) < 2000


def test_headings_and_origins(review_page, api, small_session, small_drive):
    parked = car_id(api, small_session, small_drive, PARKED)
    moving = car_id(api, small_session, small_drive, MOVING)
    page = review_page.open(session=small_session)
    page.go(5)
    shown = {lab["car"]: lab for lab in page.labels()}
    # a parked car's heading is the detector's reading, not vouched for: dashed
    assert not shown[parked]["vouched"] and shown[parked]["dashed"] not in ("", "none")
    assert shown[moving]["vouched"] and shown[moving]["dashed"] in ("", "none")
    assert {lab["origin"] for lab in shown.values()} == {"machine"}
    page.shot("frame-5")


def test_frames_without_an_image(review_page, small_session):
    page = review_page.open(session=small_session)
    k = min(WITHOUT_IMAGE)
    page.go(k)
    page.page.wait_for_selector("#image-view.without-image")
    assert page.page.get_attribute("#frame-image", "visibility") == "hidden"
    size = page.page.locator("#image-view rect.no-image")
    assert (size.get_attribute("width"), size.get_attribute("height")) == ("480", "160")
    assert page.labels()  # labels drawn all the same
    page.shot("no-image")
    page.go(k + 2)
    page.page.wait_for_selector("#image-view:not(.without-image)")


def test_crops_of_the_selected_car(review_page, api, small_session, small_drive):
    parked = car_id(api, small_session, small_drive, PARKED)
    frames = [k for k, labels in served_labels(api, small_session).items()
              if any(lab["track_id"] == parked for lab in labels)]  # fmt: skip
    page = review_page.open(session=small_session)
    page.go(3)
    page.click_label(parked)
    assert drawn(page, parked)["selected"]
    crops = page.page.locator("#crops .crop")
    assert crops.count() == min(24, len(frames))
    page.page.wait_for_function(
        "n => document.querySelectorAll('#crops .crop.drawn, #crops .crop.no-image').length >= n",
        arg=crops.count(),
    )
    assert page.page.get_attribute("#crops .crop.current", "data-frame") == "3"
    page.shot("crops")
    crops.nth(crops.count() - 1).click()
    assert page.frame() == max(frames)
    page.page.keyboard.press("Escape")
    assert not drawn(page, parked)["selected"]
