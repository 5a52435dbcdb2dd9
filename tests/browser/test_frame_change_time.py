"""How long the review page takes to change frames on a long drive: 1,000 frames, 200 parked
cars (landmarks), every frame's labels fetched at once and drawn locally. Prints the figure;
asserts only a generous bound (a frame change is a redraw, not a request)."""

from __future__ import annotations

import time

import numpy as np

from tests.browser.drive import Car, make_drive, upload

FRAMES = 1000
CARS = 200


def long_drive():
    rng = np.random.default_rng(0)
    cars = [
        Car(
            f"parked {i}",
            (float(rng.choice([-4.5, 4.5]) + rng.uniform(-0.5, 0.5)), 1.65, 10.0 + 5.0 * i),
            float(rng.choice([np.pi / 2, -np.pi / 2]) + rng.normal(0.0, 0.05)),
        )
        for i in range(CARS)
    ]
    return make_drive(cars, FRAMES, turn=0.0, images=False)


def test_frame_change_time(api, review_page):
    t0 = time.perf_counter()
    session = upload(api, long_drive(), "long drive")
    uploaded = time.perf_counter() - t0
    landmarks = len(api.get(f"/v1/sessions/{session}/map").json()["landmarks"])
    page = review_page.open(session=session)
    loaded = page.page.evaluate("window.reviewTimings.loads.at(-1)")
    page.go(400)
    # Each step: the key event, the redraw (timed by the page), then a forced style and
    # layout pass (timed here): what a frame change costs before the paint.
    steps = page.page.evaluate(
        """(n) => {
            const out = [];
            for (let i = 0; i < n; i++) {
                const t0 = performance.now();
                document.dispatchEvent(new KeyboardEvent('keydown', {key: 'j', bubbles: true}));
                document.body.getBoundingClientRect();
                document.getElementById('image-labels').getBBox();
                out.push(performance.now() - t0);
            }
            return out;
        }""",
        200,
    )
    redraws = page.page.evaluate("window.reviewTimings.frameChanges.slice(-200)")
    assert page.frame() == 600
    labels = len(page.labels())
    page.shot("frame-600")
    car = min(page.labels(), key=lambda lab: abs(lab["location"][2] - 15.0))["car"]
    page.edit(lambda: page.drag_bev(car, (0.5, 0.0)))  # an edit: post, near frames, then all
    edit = page.page.evaluate("window.reviewTimings.edits.at(-1)")
    synced = page.page.evaluate("window.reviewTimings.syncs.at(-1)")
    median, p95 = np.median(steps), np.percentile(steps, 95)
    print(
        f"\n{FRAMES} frames, {landmarks} landmarks, {labels} labels at frame 600: "
        f"frame change {median:.2f} ms median, {p95:.2f} ms p95 (redraw alone "
        f"{np.median(redraws):.2f} ms); page load {loaded:.0f} ms, an edit {edit:.0f} ms "
        f"(posted, the bundle and the labels of the frames near this one fetched, redrawn), "
        f"every frame's labels again after {synced:.0f} ms; upload {uploaded:.1f} s"
    )
    assert landmarks >= 0.9 * CARS
    assert p95 < 2000.0
