"""The viewer: static pages (three.js vendored, no CDN). `/viewer` lists sessions and draws one
session's results, read over its WebSocket in JSON mode; `/viewer/clip?clip=ID` plays an
uploaded clip's GLB beside its video, on one timeline."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import FileResponse, RedirectResponse

VIEWER_DIR = Path(__file__).resolve().parents[1] / "viewer"
MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
}

router = APIRouter(tags=["viewer"], include_in_schema=False)


def viewer_file(name: str, root: Path = VIEWER_DIR) -> Path:
    """The file `name` under `root`, refusing anything outside it or of an unknown type."""
    if "\x00" in name:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "viewer file not found")
    path = (root / name).resolve()
    if not path.is_relative_to(root.resolve()) or path.suffix not in MEDIA_TYPES:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"viewer file {name!r} not found")
    if not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"viewer file {name!r} not found")
    return path


@router.get("/viewer")
def viewer_page() -> FileResponse:
    return FileResponse(VIEWER_DIR / "index.html", media_type=MEDIA_TYPES[".html"],
                        headers={"Cache-Control": "no-cache"})  # fmt: skip


@router.get("/viewer/")
def viewer_slash(request: Request) -> RedirectResponse:
    query = f"?{request.url.query}" if request.url.query else ""
    return RedirectResponse("/viewer" + query, status_code=status.HTTP_308_PERMANENT_REDIRECT)


@router.get("/viewer/clip")
def clip_page() -> FileResponse:
    return FileResponse(VIEWER_DIR / "clip.html", media_type=MEDIA_TYPES[".html"],
                        headers={"Cache-Control": "no-cache"})  # fmt: skip


@router.get("/viewer/{name:path}")
def viewer_asset(name: str) -> FileResponse:
    path = viewer_file(name)
    return FileResponse(path, media_type=MEDIA_TYPES[path.suffix],
                        headers={"Cache-Control": "no-cache"})  # fmt: skip
