"""The review page in one browser tab (a Playwright page), with the gestures the tests make
in the page's own units: world metres in the bird's-eye view, image pixels on the image."""

from __future__ import annotations

from pathlib import Path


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

    def bev_scale(self) -> tuple[dict, float]:
        svg = self.page.locator("#bev-view")
        box = svg.bounding_box()
        view = [float(v) for v in svg.get_attribute("viewBox").split()]
        return box, box["width"] / view[2]

    def drag_bev(self, car: int, d_world: tuple[float, float], rotate: bool = False) -> None:
        """Drags car ``car`` in the bird's-eye view by (dx, dz) world metres (or, with
        ``rotate``, its handle to that offset from the car's centre)."""
        _, per_metre = self.bev_scale()
        node = self.page.locator(f"#bev-frame-cars .bev-car[data-car='{car}'] rect")
        box = node.bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        if rotate:
            handle = self.page.locator(f"#bev-frame-cars .bev-car[data-car='{car}'] .rotate-handle")
            hbox = handle.bounding_box()
            start = (hbox["x"] + hbox["width"] / 2, hbox["y"] + hbox["height"] / 2)
            end = (x + d_world[0] * per_metre, y - d_world[1] * per_metre)
        else:
            start = (x, y)
            end = (x + d_world[0] * per_metre, y - d_world[1] * per_metre)
        self.page.mouse.move(*start)
        self.page.mouse.down()
        self.page.mouse.move(*end, steps=6)
        self.page.mouse.up()

    def image_point(self, u: float, v: float) -> tuple[float, float]:
        svg = self.page.locator("#image-view")
        box = svg.bounding_box()
        view = [float(x) for x in svg.get_attribute("viewBox").split()]
        scale = box["width"] / view[2]
        return box["x"] + u * scale, box["y"] + v * scale

    def draw_box(self, bbox) -> None:
        """Draws a 2D box (image pixels) on the image, as a reviewer adding a car does."""
        self.page.mouse.move(*self.image_point(bbox[0], bbox[1]))
        self.page.mouse.down()
        self.page.mouse.move(*self.image_point(bbox[2], bbox[3]), steps=5)
        self.page.mouse.up()

    def click_label(self, car: int, shift: bool = False) -> None:
        """Clicks car ``car``'s label where it shows (not under a nearer car's)."""
        point = self.page.evaluate(
            """(car) => {
                const hit = document.querySelector(`#image-labels .label[data-car="${car}"] .hit`);
                const r = hit.getBoundingClientRect();
                for (let i = 1; i < 8; i++) for (let j = 1; j < 8; j++) {
                    const x = r.left + (r.width * i) / 8, y = r.top + (r.height * j) / 8;
                    const top = document.elementFromPoint(x, y)?.closest('.label');
                    if (top && Number(top.dataset.car) === car) return [x, y];
                }
                return null;
            }""",
            car,
        )
        assert point is not None, f"car {car}'s label is hidden under others"
        if shift:
            self.page.keyboard.down("Shift")
        self.page.mouse.click(*point)
        if shift:
            self.page.keyboard.up("Shift")

    def message(self) -> tuple[str, str]:
        node = self.page.locator("#message")
        return node.inner_text(), node.get_attribute("class") or ""


def drawn(page: ReviewPage, car: int) -> dict | None:
    """Car ``car``'s label as the page draws it in the current frame, or None."""
    return next((lab for lab in page.labels() if lab["car"] == car), None)
