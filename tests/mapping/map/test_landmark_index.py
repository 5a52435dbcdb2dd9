"""The map's neighbour indexes: anchors by position (a k-d tree kept up to date), moving
landmarks by the frames they span."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mapping.map.landmark_index import AnchorIndex, SpanIndex


def _inside(points: dict[int, np.ndarray], centre: np.ndarray, radius: float) -> list[int]:
    return sorted(i for i, p in points.items() if np.linalg.norm(p - centre) <= radius)


@pytest.mark.parametrize("min_pending", [1, 8, 10_000])  # rebuilt often, sometimes, never
def test_anchor_queries_are_the_exact_ball_as_items_move_and_go(rng, min_pending):
    index = AnchorIndex(rebuild_share=0.05, min_pending=min_pending)
    points: dict[int, np.ndarray] = {}
    for step in range(600):
        i = int(rng.integers(0, 200))
        if rng.random() < 0.15:
            index.remove(i)
            points.pop(i, None)
        else:
            points[i] = rng.uniform(-200, 200, 3)
            index.insert(i, points[i])
        if step % 37 == 0:
            centre = rng.uniform(-100, 100, 3)
            assert index.query(centre, 60.0) == _inside(points, centre, 60.0)
    assert len(index) == len(points)
    index.remove(10_000)  # absent: no error
    assert index.query(np.zeros(3), 1e6) == sorted(points)


def test_an_empty_index_answers_nothing():
    index = AnchorIndex()
    assert index.query(np.zeros(3), 100.0) == []
    index.insert(1, np.zeros(3))
    index.remove(1)
    assert index.query(np.zeros(3), 100.0) == [] and len(index) == 0


def test_a_huge_query_ends_at_once():
    # The hand-written spatial hash this replaced ran for ever on a tiny cell and a large
    # ball (its cell count overflowed); a tree query costs at most the index's size.
    index = AnchorIndex(min_pending=4)
    for i in range(50):
        index.insert(i, np.array([i * 3.0, 0.0, 0.0]))
    start = time.perf_counter()
    assert index.query(np.zeros(3), 110.0) == list(range(37))
    assert index.query(np.zeros(3), 1e300) == list(range(50))
    assert time.perf_counter() - start < 5.0


def test_span_index_finds_the_spans_that_hold_a_frame():
    index = SpanIndex(block=10)
    index.insert(3, -5, 4)  # widened before the first frame
    index.insert(1, 8, 31)  # over four blocks
    index.insert(2, 30, 30)
    assert index.query(0) == [3] and index.query(9) == [1] and index.query(30) == [1, 2]
    assert index.query(-5) == [3] and index.query(5) == [] and index.query(32) == []
    index.insert(1, 8, 45)  # a track that grew
    assert index.query(40) == [1] and len(index) == 3
    index.insert(1, 20, 21)  # moved: its old blocks forget it
    assert index.query(9) == [] and index.query(40) == []
    index.remove(2)
    index.remove(99)  # absent: no error
    assert index.query(30) == [] and index.query(21) == [1] and len(index) == 2
    index.remove(1)
    index.remove(3)
    assert not index._blocks  # every emptied block is dropped
