"""Corrections made in the review page, in a real browser against a real service: each edit
is posted, and what the page then draws is what the service answers (checked in the SVG and
over the API)."""

from __future__ import annotations

import numpy as np

from mapping.geometry.boxes import box_corners, project_boxes
from mapping.review.corrections import HUMAN_ID_BASE
from tests.browser.conftest import FALSE, MISSED, MOVING, PARKED, PARKED_FAR, SMALL_FRAMES
from tests.browser.drive import car_id, frames_of, label_of, served_labels, to_world
from tests.browser.review_page import drawn


def test_move_a_parked_car_in_the_bev(api, review_page, small_session, small_drive):
    car = car_id(api, small_session, small_drive, PARKED)
    before = served_labels(api, small_session)
    page = review_page.open(session=small_session)
    page.go(6)
    page.shot("before")
    page.edit(lambda: page.drag_bev(car, (1.5, -1.0)))
    page.shot("moved")
    after = served_labels(api, small_session)
    moved = np.add(PARKED.location_world, [1.5, 0.0, -1.0])
    frames = frames_of(after, car)
    assert len(frames) >= len(frames_of(before, car)) - 2 >= 8
    for k in frames:  # every frame's label follows, over the API ...
        label = label_of(after, k, car)
        np.testing.assert_allclose(to_world(small_drive, k, label["location"])[[0, 2]],
                                   moved[[0, 2]], atol=0.2)  # fmt: skip
        assert label["origin"] == "human"
    for k in frames:  # ... and in the page
        page.go(k)
        shown = drawn(page, car)
        assert shown is not None, k
        np.testing.assert_allclose(
            shown["location"], label_of(after, k, car)["location"], atol=2e-3
        )
        assert shown["origin"] == "human"
    node = page.page.locator(f"#bev-frame-cars .bev-car[data-car='{car}']")
    x, z = (float(v) for v in node.get_attribute("data-world").split(","))
    np.testing.assert_allclose([x, z], moved[[0, 2]], atol=0.2)
    page.shot("moved-last-frame")


def test_rotate_and_resize(api, review_page, small_session, small_drive):
    car = car_id(api, small_session, small_drive, PARKED_FAR)
    page = review_page.open(session=small_session)
    page.go(4)
    page.click_label(car)
    # the handle dragged to the car's right in the world: heading +x, rotation about y 0
    page.edit(lambda: page.drag_bev(car, (3.0, 0.0), rotate=True))
    labels = served_labels(api, small_session)
    label = label_of(labels, 4, car)
    yaw_world = label["rotation_y"] + np.arctan2(
        small_drive.poses[4][0, 2], small_drive.poses[4][0, 0]
    )
    assert abs(np.angle(np.exp(1j * yaw_world))) < 0.1
    page.page.fill("#dim-l", "4.60")
    page.edit(lambda: page.page.click("#apply-size"))
    labels = served_labels(api, small_session)
    for k in frames_of(labels, car):  # a parked car: one box in the world, every frame
        assert abs(label_of(labels, k, car)["dims"][2] - 4.6) < 1e-6
    assert drawn(page, car)["selected"]
    page.shot("rotated-resized")


def test_delete_a_false_car_and_undo(api, review_page, small_session, small_drive):
    car = car_id(api, small_session, small_drive, FALSE, frame=2)
    page = review_page.open(session=small_session)
    page.go(5)
    assert drawn(page, car) is not None
    page.click_label(car)
    page.shot("selected")
    page.edit(lambda: page.page.keyboard.press("Delete"))
    assert frames_of(served_labels(api, small_session), car) == []
    assert drawn(page, car) is None
    page.shot("deleted")
    page.edit(lambda: page.page.keyboard.press("Control+z"))  # undo brings it back
    assert frames_of(served_labels(api, small_session), car)
    assert drawn(page, car) is not None
    page.click_label(car)
    page.edit(lambda: page.page.click("#delete"))
    page.edit(lambda: page.page.keyboard.press("u"))
    assert drawn(page, car) is not None
    corrections = api.get(f"/v1/sessions/{small_session}/corrections").json()["corrections"]
    assert corrections == []  # both deletes undone


def test_add_a_missed_car(api, review_page, small_session, small_drive):
    k = 10
    T_cam_world = np.linalg.inv(small_drive.poses[k])
    where_cam = T_cam_world[:3, :3] @ MISSED.at(k) + T_cam_world[:3, 3]
    rotation_y = MISSED.yaw_world - np.arctan2(
        small_drive.poses[k][0, 2], small_drive.poses[k][0, 0]
    )
    corners = box_corners(np.array(MISSED.dims), where_cam, rotation_y)
    bbox, valid = project_boxes(small_drive.camera, corners[None])
    assert valid[0]
    page = review_page.open(session=small_session)
    page.go(k)
    page.page.keyboard.press("a")
    page.edit(lambda: page.draw_box(bbox[0]))
    page.shot("added")
    labels = served_labels(api, small_session)
    added = [lab for lab in labels[k] if lab["track_id"] >= HUMAN_ID_BASE]
    assert len(added) == 1 and added[0]["origin"] == "human"
    new = added[0]["track_id"]
    world = to_world(small_drive, k, added[0]["location"])
    assert np.hypot(*(world - MISSED.at(k))[[0, 2]]) < 2.0, world  # lifted onto the ground
    assert abs(world[1] - 1.65) < 0.05
    np.testing.assert_allclose(added[0]["dims"], [1.53, 1.63, 3.88])
    shown = drawn(page, new)
    assert shown is not None and shown["selected"] and shown["origin"] == "human"
    # then adjusted: moved onto the car in the bird's-eye view
    shift = (MISSED.at(k) - world)[[0, 2]]
    page.edit(lambda: page.drag_bev(new, (float(shift[0]), float(shift[1]))))
    world = to_world(
        small_drive, k, label_of(served_labels(api, small_session), k, new)["location"]
    )
    assert np.hypot(*(world - MISSED.at(k))[[0, 2]]) < 0.3
    page.shot("added-moved")


def test_split_then_merge(api, review_page, small_session, small_drive):
    car = car_id(api, small_session, small_drive, PARKED)
    frames = frames_of(served_labels(api, small_session), car)
    cut = frames[len(frames) // 2]
    page = review_page.open(session=small_session)
    page.go(cut)
    page.click_label(car)
    page.edit(lambda: page.page.keyboard.press("s"))
    labels = served_labels(api, small_session)
    after = [lab["track_id"] for lab in labels[cut] if lab["track_id"] >= HUMAN_ID_BASE]
    assert len(after) == 1
    part = after[0]
    assert frames_of(labels, car) == [k for k in frames if k < cut]
    assert frames_of(labels, part) == [k for k in frames if k >= cut]
    assert drawn(page, part)["selected"]
    page.shot("split")
    # merge: the first part selected a frame before the cut, the second shift-clicked after
    page.go(cut - 1)
    page.click_label(car)
    page.go(cut)
    page.click_label(part, shift=True)
    assert page.page.inner_text("#car-second") == f"L{part}"
    page.edit(lambda: page.page.click("#merge"))
    labels = served_labels(api, small_session)
    assert frames_of(labels, car) == frames
    assert frames_of(labels, part) == []
    page.shot("merged")


def test_parked_moving_and_reviewed(api, review_page, small_session, small_drive):
    car = car_id(api, small_session, small_drive, MOVING)
    page = review_page.open(session=small_session)
    page.go(3)
    page.click_label(car)
    assert page.page.inner_text("#car-motion") == "moving"
    page.edit(lambda: page.page.keyboard.press("p"))
    cars = {c["id"]: c for c in api.get(f"/v1/sessions/{small_session}/review").json()["cars"]}
    assert cars[car]["motion"] == "parked"
    assert page.page.inner_text("#car-motion") == "parked"
    page.edit(lambda: page.page.click("#moving"))
    page.page.fill("#review-first", "0")
    page.page.fill("#review-last", "9")
    page.edit(lambda: page.page.click("#mark-range"))
    assert api.get(f"/v1/sessions/{small_session}/review").json()["reviewed"] == [[0, 9]]
    assert page.page.is_visible("#frame-reviewed")
    page.go(12)
    assert not page.page.is_visible("#frame-reviewed")
    page.shot("reviewed")


def test_two_reviewers_conflict(api, review_page, second_page, small_session, small_drive):
    car = car_id(api, small_session, small_drive, PARKED)
    ana = review_page.open(reviewer="ana", session=small_session)
    ben = second_page.open(reviewer="ben", session=small_session)
    for page in (ana, ben):
        page.go(6)
    ana.edit(lambda: ana.drag_bev(car, (1.0, 0.0)))
    made = api.get(f"/v1/sessions/{small_session}/corrections").json()["corrections"]
    assert [c["reviewer"] for c in made] == ["ana"]
    stale = ben.version()
    ben.edit(lambda: ben.drag_bev(car, (-1.0, 0.0)))  # seen before ana's: a 409
    text, kind = ben.message()
    assert "error" in kind and "onflict" in text and made[0]["id"] in text, text
    assert ben.page.get_attribute("#message", "data-correction") == made[0]["id"]
    assert ben.version() > stale  # reloaded: ben now sees ana's move
    labels = served_labels(api, small_session)
    want = to_world(small_drive, 6, label_of(labels, 6, car)["location"])
    got = to_world(small_drive, 6, drawn(ben, car)["location"])
    np.testing.assert_allclose(got, want, atol=2e-3)
    np.testing.assert_allclose(want[[0, 2]], np.add(np.asarray(PARKED.location_world)[[0, 2]], [1.0, 0]),
                               atol=0.2)  # fmt: skip
    assert len(api.get(f"/v1/sessions/{small_session}/corrections").json()["corrections"]) == 1
    ben.shot("conflict")
    ben.edit(lambda: ben.drag_bev(car, (-1.0, 0.0)))  # now on the current revision: taken
    assert "error" not in ben.message()[1]


def test_reload_keeps_everything(api, review_page, small_session, small_drive):
    moved_car = car_id(api, small_session, small_drive, PARKED)
    false_car = car_id(api, small_session, small_drive, FALSE, frame=2)
    page = review_page.open(session=small_session)
    page.go(7)
    page.edit(lambda: page.drag_bev(moved_car, (0.0, 2.0)))
    page.click_label(false_car)
    page.edit(lambda: page.page.keyboard.press("Delete"))
    page.edit(lambda: page.page.click("#mark-all"))
    shown = drawn(page, moved_car)
    version = page.version()
    page.page.wait_for_function("location.hash.endsWith('&frame=7')")
    page.page.reload()  # the key is the tab's; the session and frame are in the address
    page.wait_ready(small_session)
    assert page.version() == version and page.frame() == 7
    assert drawn(page, false_car) is None
    np.testing.assert_allclose(drawn(page, moved_car)["location"], shown["location"], atol=1e-3)
    assert page.page.inner_text("#reviewed-list") == f"0–{SMALL_FRAMES - 1}"
    assert page.page.locator("#corrections li").count() == 3
    page.shot("reloaded")
    page.edit(lambda: page.page.keyboard.press("u"))  # undo still works after the reload
    assert page.page.locator("#corrections li").count() == 2


def test_keyframes_of_a_moving_car(api, review_page, small_session, small_drive):
    car = car_id(api, small_session, small_drive, MOVING)
    page = review_page.open(session=small_session)
    for k in (10, 16):  # two keyframes, each a drag in that frame's bird's-eye view
        page.go(k)
        page.edit(lambda: page.drag_bev(car, (0.6, 0.0)))
    labels = served_labels(api, small_session)
    origins = {k: label_of(labels, k, car)["origin"] for k in range(8, 19)}
    assert origins[10] == origins[16] == "human"
    assert {origins[k] for k in range(11, 16)} == {"interpolated"}
    assert origins[8] == origins[18] == "machine"
    page.go(13)
    shown = drawn(page, car)
    assert shown["origin"] == "interpolated"
    stroke = page.page.eval_on_selector(
        f"#image-labels .label[data-car='{car}'] .box", "n => getComputedStyle(n).stroke"
    )
    assert stroke == "rgb(61, 155, 255)"  # interpolated: blue (human orange, machine green)
    page.shot("interpolated")


def test_hide_in_a_frame_and_trim(api, review_page, small_session, small_drive):
    car = car_id(api, small_session, small_drive, PARKED)
    before = frames_of(served_labels(api, small_session), car)
    assert len(before) > 6
    page = review_page.open(session=small_session)
    page.go(before[2])
    page.click_label(car)
    page.edit(lambda: page.page.keyboard.press("h"))  # hide it in this frame only
    assert frames_of(served_labels(api, small_session), car) == [
        k for k in before if k != before[2]
    ]
    assert drawn(page, car) is None
    page.shot("hidden")
    page.go(before[4])
    page.click_label(car)
    page.page.fill("#review-first", str(before[3]))
    page.page.fill("#review-last", str(before[5]))
    page.edit(lambda: page.page.click("#trim"))
    assert frames_of(served_labels(api, small_session), car) == before[3:6]
    page.go(before[6])
    assert drawn(page, car) is None
    page.shot("trimmed")
    ops = [c["op"] for c in api.get(f"/v1/sessions/{small_session}/corrections").json()[
        "corrections"]]  # fmt: skip
    assert ops == ["hide", "trim"]


def test_an_edit_shows_in_this_frame_before_every_frame_is_fetched(
    api, review_page, small_session, small_drive
):
    car = car_id(api, small_session, small_drive, PARKED)
    page = review_page.open(session=small_session)
    page.go(6)
    held: list = []

    def hold_all_labels(route):  # the labels of every frame (no range): held back
        if "first=" in route.request.url:
            route.continue_()
        else:
            held.append(route)

    page.page.route("**/labels*", hold_all_labels)
    page.drag_bev(car, (1.5, -1.0))
    page.page.wait_for_function("document.body.dataset.state === 'syncing'", timeout=30_000)
    moved = np.add(PARKED.location_world, [1.5, 0.0, -1.0])
    shown = drawn(page, car)
    assert shown is not None and shown["origin"] == "human"
    np.testing.assert_allclose(to_world(small_drive, 6, shown["location"])[[0, 2]],
                               moved[[0, 2]], atol=0.2)  # fmt: skip
    assert len(held) == 1
    held[0].continue_()
    page.page.wait_for_function("document.body.dataset.state === 'ready'", timeout=30_000)
    far = max(frames_of(served_labels(api, small_session), car))
    page.go(far)
    assert drawn(page, car)["origin"] == "human"  # every frame's labels, once they came
    page.page.unroute("**/labels*")
