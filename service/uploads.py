"""Request bodies of frame uploads: read only once the request holds an admission slot,
into a spool, within a deadline; then parsed from the spool in a worker thread.

The spool is a temporary file that stays in memory up to :data:`SPOOL_MEMORY_BYTES` and
goes to disk beyond, so a process holds at most its admission slots' bodies, and a large
body is on disk, not in memory. A body that has not arrived within the deadline is a 408
(:class:`~service.errors.TimedOut`): a client that stops sending cannot hold a slot, or its
bytes, for longer. (Before, a raw-body ``PUT`` read its whole body into memory before any
admission, with no time limit.) No fastapi here: the routes pass the ASGI ``receive``.
"""

from __future__ import annotations

import tempfile
from collections import deque
from typing import IO
from urllib.parse import parse_qsl

import anyio
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.types import Message, Receive

from service.admission import ClientGone
from service.errors import BadRequest, InvalidInput, TimedOut

__all__ = ["SPOOL_MEMORY_BYTES", "BodyReader", "form_parts"]

SPOOL_MEMORY_BYTES = 1 << 20
_CHUNK = 1 << 20


class BodyReader:
    """A request's body, read after its admission slot is granted.

    :meth:`gone` (for :meth:`~service.admission.Admission.slot`) polls for a disconnect
    without waiting; a body chunk it reads meanwhile is kept for :meth:`spool`. That holds at
    most one chunk (≤ 64 KiB in uvicorn) per poll, every 50 ms of the wait for a slot.
    """

    def __init__(self, receive: Receive):
        self._receive = receive
        self._kept: deque[Message] = deque()
        self._disconnected = False

    async def gone(self) -> bool:
        if not self._disconnected:
            with anyio.CancelScope() as scope:
                scope.cancel()  # only a message that is there already
                message = await self._receive()
                if message["type"] == "http.disconnect":
                    self._disconnected = True
                else:
                    self._kept.append(message)
        return self._disconnected

    async def _next(self) -> Message:
        return self._kept.popleft() if self._kept else await self._receive()

    async def spool(self, timeout_s: float) -> IO[bytes]:
        """The whole body, in a spool positioned at its start.

        Raises:
            TimedOut: the body did not end within ``timeout_s`` seconds.
            ClientGone: the client disconnected before the body ended.
        """
        spool = tempfile.SpooledTemporaryFile(max_size=SPOOL_MEMORY_BYTES)
        try:
            with anyio.fail_after(timeout_s):
                while True:
                    message = await self._next()
                    if message["type"] == "http.disconnect":
                        raise ClientGone
                    chunk = message.get("body", b"")
                    if chunk and spool._rolled:  # type: ignore[attr-defined]  # on disk
                        await anyio.to_thread.run_sync(spool.write, chunk)
                    elif chunk:
                        spool.write(chunk)
                    if not message.get("more_body", False):
                        break
        except TimeoutError:
            spool.close()
            raise TimedOut(
                f"the body did not arrive within {timeout_s:g} s (SELFSUP3D_BODY_TIMEOUT_S)",
                "body",
            ) from None
        except BaseException:
            spool.close()
            raise
        spool.seek(0)
        return spool


class Part:
    """One part of a multipart body: its name and its bytes."""

    __slots__ = ("data", "name")

    def __init__(self) -> None:
        self.name: str | None = None
        self.data = bytearray()


def form_parts(
    spool: IO[bytes], content_type: str, max_parts: int, max_part_bytes: dict[str, int]
) -> list[tuple[str, bytes]]:
    """The (name, bytes) parts of a spooled form body, in order: ``multipart/form-data``
    (what the API documents) or ``application/x-www-form-urlencoded`` (fields only).

    Args:
        spool: the body (see :meth:`BodyReader.spool`).
        content_type: the request's ``Content-Type`` header.
        max_parts: more parts are refused.
        max_part_bytes: the largest part by name; ``"*"``: any other name.

    Raises:
        InvalidInput: on ``body``: not a form.
        BadRequest: on ``body``: malformed (no boundary, a part without a name, …), too
            many parts, or a part over its size.
    """
    kind, options = parse_options_header(content_type)
    if kind == b"application/x-www-form-urlencoded":
        fields = parse_qsl(spool.read().decode("latin-1"), keep_blank_values=True)
        pairs = [(name, value.encode("utf-8", "surrogateescape")) for name, value in fields]
        if len(pairs) > max_parts:
            raise BadRequest(f"more than {max_parts} parts", "body")
        for name, payload in pairs:
            limit = max_part_bytes.get(name, max_part_bytes["*"])
            if len(payload) > limit:
                raise BadRequest(f"part {name!r} exceeds {limit} bytes", "body")
        return pairs
    if kind != b"multipart/form-data":
        raise InvalidInput("expected a multipart/form-data body", "body")
    if b"boundary" not in options:
        raise BadRequest("malformed multipart body: no boundary", "body")
    parts: list[Part] = []
    header: dict[str, bytes] = {"field": b"", "value": b"", "disposition": b""}

    def begin() -> None:
        if len(parts) >= max_parts:
            raise BadRequest(f"more than {max_parts} parts", "body")
        parts.append(Part())

    def data(buffer: bytes, start: int, end: int) -> None:
        part = parts[-1]
        part.data += buffer[start:end]
        limit = max_part_bytes.get(part.name or "", max_part_bytes["*"])
        if len(part.data) > limit:
            raise BadRequest(f"part {part.name!r} exceeds {limit} bytes", "body")

    def header_end() -> None:
        if header["field"].lower() == b"content-disposition":
            header["disposition"] = header["value"]
        header["field"] = header["value"] = b""

    def headers_finished() -> None:
        _, params = parse_options_header(header["disposition"])
        header["disposition"] = b""
        if b"name" not in params:
            raise BadRequest('a part without a name (Content-Disposition "name")', "body")
        parts[-1].name = params[b"name"].decode("latin-1")

    callbacks = {
        "on_part_begin": begin,
        "on_part_data": data,
        "on_header_field": lambda b, s, e: header.__setitem__("field", header["field"] + b[s:e]),
        "on_header_value": lambda b, s, e: header.__setitem__("value", header["value"] + b[s:e]),
        "on_header_end": header_end,
        "on_headers_finished": headers_finished,
    }
    parser = MultipartParser(options[b"boundary"], callbacks)  # type: ignore[arg-type]
    try:
        while chunk := spool.read(_CHUNK):
            parser.write(chunk)
        parser.finalize()
    except FormParserError as exc:
        raise BadRequest(f"malformed multipart body: {exc}", "body") from None
    return [(p.name or "", bytes(p.data)) for p in parts]
