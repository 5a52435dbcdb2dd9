"""The review page: the static HTML, ES modules and CSS of ``service/review/``, served at
``/review/`` (no build step; the page talks to the API with the key its user types)."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

__all__ = ["PAGE_DIR", "mount_review_page"]

PAGE_DIR = Path(__file__).resolve().parent / "review"


def mount_review_page(app: FastAPI) -> None:
    """Serves :data:`PAGE_DIR` at ``/review`` (``/review/`` answers its ``index.html``)."""
    app.mount("/review", StaticFiles(directory=PAGE_DIR, html=True), name="review")
