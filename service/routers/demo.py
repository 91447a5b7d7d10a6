"""``GET /demo``: the browser page that steers a character live over ``/v1/stream``.

The page is three files shipped inside the package (``service/static/demo/``), served as they are,
with a Content-Security-Policy that lets it reach nothing but this server (no CDN, works offline).
No auth: the files hold no data; the page sends the API key (``#key=...``) to the API itself.
"""

from __future__ import annotations

from importlib import resources

from fastapi import APIRouter
from fastapi.responses import Response

from service.errors import NotFound

FILES = {"index.html": "text/html; charset=utf-8", "demo.js": "text/javascript; charset=utf-8",
         "demo.css": "text/css; charset=utf-8"}
HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
                               "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'",
    "Cache-Control": "no-cache",
    "X-Content-Type-Options": "nosniff",
}


def _read(name: str) -> bytes:
    return resources.files("service").joinpath("static", "demo", name).read_bytes()


def demo_router() -> APIRouter:
    """The page's routes; its files are read once, when the app is built."""
    files = {name: _read(name) for name in FILES}
    router = APIRouter(tags=["demo"])

    @router.get("/demo", response_class=Response, summary="The browser demo: steer the character live")
    async def page() -> Response:
        return Response(files["index.html"], media_type=FILES["index.html"], headers=HEADERS)

    @router.get("/demo/{name}", response_class=Response, include_in_schema=False)
    async def asset(name: str) -> Response:
        if name not in files or name == "index.html":
            raise NotFound(f"/demo/{name[:40]}: no such file (the page is at /demo)")
        return Response(files[name], media_type=FILES[name], headers=HEADERS)

    return router
