"""Fixtures of the review page's browser tests: a real service (uvicorn in a subprocess, real
SQLite, real HTTP; no model: the drives carry precomputed detections), Debian's chromium driven
by Playwright, and the page opened with a tab's API key.

Playwright cannot download its browsers here; the tests launch the system's chromium. Without
one the tests are skipped, except under CI (``CI=true``), where a missing browser fails them.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.browser.drive import Car, Drive, make_drive, upload
from tests.browser.review_page import ReviewPage
from tests.service.conftest import AUTH_A, AUTH_B, ServerProcess

CI = os.environ.get("CI", "").lower() == "true"


def chromium_path() -> str | None:
    """The system chromium (Debian's package installs /usr/bin/chromium), or None."""
    found = shutil.which("chromium") or "/usr/bin/chromium"
    return found if Path(found).exists() else None


def _unavailable(reason: str) -> None:
    if CI:
        pytest.fail(f"{reason} (CI=true: the browser tests must run)", pytrace=False)
    pytest.skip(reason)


# Package scope: Playwright's sync API keeps an event loop running in this thread while it is
# started, and asyncio.run() refuses to run under it, so it must stop before other tests run.
@pytest.fixture(scope="package")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("playwright is not installed (pip install -e '.[dev]')")
    executable = chromium_path()
    if executable is None:
        _unavailable("no chromium on this machine (apt-get install chromium)")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=executable)
        yield browser
        browser.close()


@pytest.fixture(scope="package")
def server(tmp_path_factory) -> Iterator[ServerProcess]:
    """One live service for the browser tests (each test makes its own session), without a
    model."""
    proc = ServerProcess(tmp_path_factory.mktemp("store"), None).start()
    yield proc
    proc.stop()


@pytest.fixture
def api(server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, headers=AUTH_A, timeout=60.0) as client:
        yield client


@pytest.fixture
def api_b(server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, headers=AUTH_B, timeout=60.0) as client:
        yield client


# The small drive: 40 frames on a gently turning road, two parked cars, a car driving ahead,
# a false car (a static object read as a car for 13 frames) and a car the detector misses;
# frames 20 and 21 came without an image.
PARKED = Car("parked", (-4.0, 1.65, 18.0), np.pi / 2)
PARKED_FAR = Car("parked far", (4.5, 1.65, 30.0), -np.pi / 2)
MOVING = Car("moving", (3.2, 1.65, 9.0), -np.pi / 2, speed=1.3)
FALSE = Car("false", (-5.5, 1.65, 26.0), 0.0, frames=(2, 14))
MISSED = Car("missed", (-4.2, 1.65, 44.0), np.pi / 2, detected=False)
SMALL_CARS = [PARKED, PARKED_FAR, MOVING, FALSE, MISSED]
SMALL_FRAMES = 40
WITHOUT_IMAGE = frozenset({20, 21})


@pytest.fixture(scope="session")
def small_drive() -> Drive:
    return make_drive(SMALL_CARS, SMALL_FRAMES, without_image=WITHOUT_IMAGE)


@pytest.fixture
def small_session(api, small_drive) -> str:
    """A fresh session of the small drive (each test edits its own)."""
    return upload(api, small_drive, "small drive")


@pytest.fixture
def review_page(browser, server, tmp_path) -> Iterator[ReviewPage]:
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    page = context.new_page()
    review = ReviewPage(page, server.url, tmp_path)
    yield review
    context.close()
    assert not review.errors, review.errors


@pytest.fixture
def second_page(browser, server, tmp_path) -> Iterator[ReviewPage]:
    """Another reviewer's tab (its own browser context: its own key and storage)."""
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    review = ReviewPage(context.new_page(), server.url, tmp_path)
    yield review
    context.close()
    assert not review.errors, review.errors
