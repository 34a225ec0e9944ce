"""Raw request bodies (frames, clip uploads) read under a size limit: refused with 413 as soon
as the declared or the received size passes it, before more of the body is read."""

from __future__ import annotations

from collections.abc import AsyncIterator

from fastapi import HTTPException, Request, status


def refuse_declared(request: Request, limit: int, what: str) -> None:
    """413 when the request's Content-Length declares more than ``limit`` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise HTTPException(
            status.HTTP_413_REQUEST_ENTITY_TOO_LARGE,
            f"{what} of {declared} bytes: the limit is {limit} bytes",
        )


async def limited_chunks(request: Request, limit: int, what: str) -> AsyncIterator[bytes]:
    """The body's chunks as they arrive; 413 once more than ``limit`` bytes have come."""
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(
                status.HTTP_413_REQUEST_ENTITY_TOO_LARGE,
                f"{what} over {limit} bytes: the limit is {limit} bytes",
            )
        yield chunk
