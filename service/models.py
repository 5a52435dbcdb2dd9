"""The model registry: uploaded ONNX models per tenant, the active one, and hot swap.

Versions are content addresses (the first 16 hex digits of the file's SHA-256), so uploading the
same file twice is idempotent. Model files live in the store's blob directory; rows in the
``models`` table. The builtin model (``Settings.model_path``) is shared by every tenant and is
active for a tenant until it activates another.

Hot swap: ``activate`` only flips a row — the model was loaded and self-tested when it was
uploaded, so activation cannot fail on a corrupt file. A frame takes a reference to the active
:class:`~service.inference.Detector` when it starts and keeps it to the end, so an in-flight
request finishes on the model it started with, and every frame records that model's version.
Several worker processes agree on the active model because they read it from the store.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from service.errors import Conflict, InvalidInput, NotReady, ResourceNotFound
from service.inference import Detector, ModelInvalid
from service.store import NotFound, Store

__all__ = ["SHARED_TENANT", "ModelRegistry", "model_version"]

log = logging.getLogger("selfsup3d.service")

SHARED_TENANT = ""  # models owned by no tenant (the builtin one) are visible to all


def model_version(data: bytes) -> str:
    """The registry version of a model file: first 16 hex digits of its SHA-256."""
    return hashlib.sha256(data).hexdigest()[:16]


class ModelRegistry:
    """Loads, caches and activates models. Thread-safe.

    Args:
        store: the embedded store (rows + blobs).
        intra_op_threads: onnxruntime intra-op threads per run.
        slots: concurrent onnxruntime runs allowed in this process.
        on_wait: queue-depth callback, see :class:`~service.inference.Detector`.
        cache_size: loaded models kept in memory.
        active_ttl_s: how long a frame may be detected with the tenant's active version as
            read from the store before it is read again (0: every frame reads it). Changes
            made through this registry take effect at once; those made through another
            replica within this time. Reading it costs up to three queries, once per frame
            otherwise.
        clock: the monotonic clock the TTL is measured on (a test passes its own).
    """

    def __init__(
        self,
        store: Store,
        intra_op_threads: int = 0,
        slots: int = 2,
        on_wait: Callable[[int], None] | None = None,
        cache_size: int = 4,
        active_ttl_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.store = store
        self._threads = intra_op_threads
        self._slots = threading.BoundedSemaphore(slots)
        self._on_wait = on_wait
        self._cache: OrderedDict[str, Detector] = OrderedDict()
        self._cache_size = cache_size
        self._lock = threading.Lock()
        self._active_ttl_s = active_ttl_s
        self._clock = clock
        self._active: dict[str, tuple[float, str | None]] = {}  # tenant → (read at, version)
        self._generation = 0  # bumped by every change made here: older reads are not kept

    def _changed(self) -> None:
        """Forgets the active versions read from the store (after a change made here)."""
        with self._lock:
            self._active.clear()
            self._generation += 1

    def _load(self, data: bytes | str, version: str) -> Detector:
        return Detector(data, version, self._threads, self._slots, self._on_wait)

    def _remember(self, detector: Detector) -> None:
        with self._lock:
            self._cache[detector.version] = detector
            self._cache.move_to_end(detector.version)
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)

    def register_builtin(self, path: Path) -> dict[str, Any]:
        """Registers the configured default model (shared by all tenants).

        Raises:
            ModelInvalid: the file is missing or not a runnable model (fail fast at start-up).
        """
        if not path.is_file():
            raise ModelInvalid(f"model file not found: {path}")
        data = path.read_bytes()
        row = self._add(SHARED_TENANT, data, name=f"builtin:{path.name}", field="model_path")
        # Configured again and self-tested: an earlier run-time failure no longer holds.
        self.store.clear_model_failure(row["version"])
        self._changed()
        return self.describe(SHARED_TENANT, row["version"])

    def upload(self, tenant: str, data: bytes, name: str) -> dict[str, Any]:
        """Validates (load + self-test) and stores a model for ``tenant``; does not activate it.

        Raises:
            InvalidInput: field ``model``, when the bytes are not a runnable model.
        """
        try:
            return self._add(tenant, data, name=name, field="model")
        except ModelInvalid as exc:
            raise InvalidInput(str(exc), "model") from None

    def _add(self, tenant: str, data: bytes, name: str, field: str) -> dict[str, Any]:
        version = model_version(data)
        detector = self._load(data, version)  # raises ModelInvalid before anything is stored
        sha = self.store.put_blob(data)
        self.store.add_model(tenant, version, name, sha, len(data))
        self._changed()
        self._remember(detector)
        return self.describe(tenant, version)

    def describe(self, tenant: str, version: str) -> dict[str, Any]:
        try:
            row = self.store.get_model(tenant, version)
        except NotFound:
            raise ResourceNotFound(f"unknown model version {version!r}", "version") from None
        active = self.active_version(tenant)
        return self._row(row, active, self.store.model_failure(version))

    @staticmethod
    def _row(row: dict[str, Any], active: str | None, failure: str | None) -> dict[str, Any]:
        row = dict(row, active=row["version"] == active, failure=failure)
        row["shared"] = row.pop("tenant") == SHARED_TENANT
        return row

    def list(self, tenant: str) -> list[dict[str, Any]]:
        active = self.active_version(tenant)
        failures = self.store.model_failures()  # one query, not one per model
        rows = self.store.list_models(tenant)
        return [self._row(row, active, failures.get(row["version"])) for row in rows]

    def activate(self, tenant: str, version: str) -> dict[str, Any]:
        """Makes ``version`` the tenant's active model (404 if the tenant cannot see it,
        409 if it failed at run time)."""
        self.describe(tenant, version)
        self.get(tenant, version)  # loadable here before anyone is switched to it
        self.store.set_active_model(tenant, version)
        self._changed()
        return self.describe(tenant, version)

    def active_version(self, tenant: str) -> str | None:
        """The tenant's active version; else the newest shared model that has not failed;
        None if there is none."""
        version = self.store.active_model(tenant)
        if version is not None:
            return version
        failed = self.store.failed_models()
        shared = [
            m for m in self.store.list_models(tenant)
            if m["tenant"] == SHARED_TENANT and m["version"] not in failed
        ]  # fmt: skip
        return shared[-1]["version"] if shared else None

    def _active_version_cached(self, tenant: str) -> str | None:
        """:meth:`active_version`, as read at most ``active_ttl_s`` ago."""
        now = self._clock()
        with self._lock:
            hit, generation = self._active.get(tenant), self._generation
        if hit is not None and now - hit[0] < self._active_ttl_s:
            return hit[1]
        version = self.active_version(tenant)
        with self._lock:
            if generation == self._generation:  # no change here while it was read
                self._active[tenant] = (now, version)
        return version

    def fail(self, version: str, exc: BaseException) -> None:
        """Marks ``version`` failed after an error at run time: it is dropped from the cache,
        and every tenant that had it active goes back to its previous model (see
        :meth:`service.store.Store.fail_model`). The tenant sees the error's class; the
        server log has the whole error."""
        log.error("model %s failed at run time; marked failed", version, exc_info=exc)
        self.store.fail_model(version, f"failed at run time ({type(exc).__name__})")
        with self._lock:
            self._cache.pop(version, None)
        self._changed()

    def get(self, tenant: str, version: str | None = None) -> Detector:
        """The loaded detector of ``version`` (default: the tenant's active one).

        Raises:
            NotReady: no model is registered at all.
            ResourceNotFound: ``version`` is not visible to the tenant.
        """
        if version is not None:
            model = self.describe(tenant, version)  # the tenant's, before any cache
            if model["failure"] is not None:
                raise Conflict(f"model {version} {model['failure']}", "model_version")
        version = version or self._active_version_cached(tenant)
        if version is None:
            raise NotReady("no model is registered; upload one or configure model_path")
        with self._lock:
            detector = self._cache.get(version)
        if detector is not None:
            return detector
        model = self.describe(tenant, version)
        path = self.store.blob_path(model["sha256"])
        try:
            detector = self._load(str(path), version)
        except ModelInvalid:
            # The reason names server paths: it goes to the log, not to the tenant.
            log.exception("model %s cannot be loaded", version)
            raise NotReady(
                f"model {version} cannot be loaded (see the server log)", "version"
            ) from None
        self._remember(detector)
        return detector
