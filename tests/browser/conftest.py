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


@pytest.fixture(scope="session")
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


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[ServerProcess]:
    """One live service per test module, without a model."""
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
# a false car (a static object read as a car for 13 frames) and a car the detector misses.
PARKED = Car("parked", (-4.0, 1.65, 18.0), np.pi / 2)
PARKED_FAR = Car("parked far", (4.5, 1.65, 30.0), -np.pi / 2)
MOVING = Car("moving", (3.2, 1.65, 9.0), -np.pi / 2, speed=1.3)
FALSE = Car("false", (-5.5, 1.65, 26.0), 0.0, frames=(2, 14))
MISSED = Car("missed", (-4.2, 1.65, 44.0), np.pi / 2, detected=False)
SMALL_CARS = [PARKED, PARKED_FAR, MOVING, FALSE, MISSED]
SMALL_FRAMES = 40


@pytest.fixture(scope="session")
def small_drive() -> Drive:
    return make_drive(SMALL_CARS, SMALL_FRAMES)


@pytest.fixture
def small_session(api, small_drive) -> str:
    """A fresh session of the small drive (each test edits its own)."""
    return upload(api, small_drive, "small drive")


class ReviewPage:
    """The review page in one browser tab, with the actions the tests take."""

    def __init__(self, page, base_url: str, shots: Path):
        self.page = page
        self.base_url = base_url
        self.shots = shots
        self.errors: list[str] = []
        page.on("pageerror", lambda exc: self.errors.append(str(exc)))

    def open(self, key: str = "key-a", reviewer: str = "ana", session: str | None = None):
        url = f"{self.base_url}/review/"
        if session:
            url += f"#session={session}"
        self.page.goto(url)
        self.page.fill("#api-key", key)
        self.page.fill("#reviewer", reviewer)
        self.page.click("#key-submit")
        self.wait_ready(session)
        return self

    def wait_ready(self, session: str | None = None) -> None:
        state = "ready" if session else "sessions"
        self.page.wait_for_selector(f"body[data-state={state}]", timeout=30_000)

    def version(self) -> int:
        return int(self.page.get_attribute("body", "data-version"))

    def shot(self, name: str) -> None:
        """A screenshot of the whole page and of each view into the test's folder."""
        self.page.screenshot(path=self.shots / f"{name}.png", full_page=True)
        for view in ("image-view", "bev-view"):
            node = self.page.query_selector(f"#{view}")
            if node and node.is_visible():
                node.screenshot(path=self.shots / f"{name}-{view}.png")

    def frame(self) -> int:
        return int(self.page.inner_text("#frame-number"))

    def go(self, index: int) -> None:
        self.page.evaluate(
            """(index) => { const s = document.getElementById('frame-slider');
            s.value = index; s.dispatchEvent(new Event('input')); }""",
            index,
        )

    def labels(self) -> list[dict]:
        """The current frame's labels as the image view draws them."""
        return self.page.eval_on_selector_all(
            "#image-labels .label",
            """nodes => nodes.map(n => ({car: Number(n.dataset.car),
                frame: Number(n.dataset.frame), origin: n.dataset.origin,
                vouched: n.dataset.vouched === 'true',
                location: n.dataset.location.split(',').map(Number),
                selected: n.classList.contains('selected'),
                dashed: getComputedStyle(n.querySelector('.heading') || n).strokeDasharray}))""",
        )

    def edit(self, action) -> None:
        """Runs ``action`` (an edit) and waits for the page to show the service's answer."""
        before = self.version()
        action()
        self.page.wait_for_function(
            "v => document.body.dataset.state === 'ready' && "
            "Number(document.body.dataset.version) !== v",
            arg=before,
            timeout=30_000,
        )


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
