"""The review page in a real browser against a real service: the sessions, a drive scrubbed
frame by frame with its labels drawn over the image and in the bird's-eye view."""

from __future__ import annotations

import numpy as np

from tests.browser.conftest import SMALL_FRAMES


def test_page_is_served(api, server):
    import httpx

    page = httpx.get(server.url + "/review/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert '<script type="module" src="app.js">' in page.text
    assert (
        httpx.get(server.url + "/review/app.js")
        .headers["content-type"]
        .startswith(("text/javascript", "application/javascript"))
    )


def test_sessions_then_scrub(review_page, small_session, small_drive):
    page = review_page.open()
    row = page.page.locator(f"tr[data-session='{small_session}']")
    assert row.count() == 1
    page.shot("sessions")
    row.locator("button.open-session").click()
    page.wait_ready(small_session)
    assert page.frame() == 0
    page.shot("frame-0")
    seen = {}
    for k in range(SMALL_FRAMES):
        labels = page.labels()
        seen[k] = labels
        assert all(lab["frame"] == k for lab in labels)
        page.page.keyboard.press("ArrowRight" if k % 2 else "j")
    assert page.frame() == SMALL_FRAMES - 1
    page.page.keyboard.press("k")
    assert page.frame() == SMALL_FRAMES - 2
    # The labels drawn are the service's
    for k in (0, 10, 20):
        served = page.page.evaluate(
            "k => fetch(`/v1/sessions/${location.hash.split('=')[1].split('&')[0]}/frames/${k}/labels`, {headers: {Authorization: 'Bearer key-a'}}).then(r => r.json())",
            k,
        )
        assert sorted(lab["track_id"] for lab in served["labels"]) == sorted(
            lab["car"] for lab in seen[k]
        )
    timings = page.page.evaluate("window.reviewTimings.frameChanges")
    assert len(timings) >= SMALL_FRAMES
    print("frame change ms: median", np.median(timings))
