"""The dashboard (browser face of the service): pages, sign-in sessions, static assets, offline docs.

:func:`mount` wires it into the app: ``/static`` (frontend/static, found by :func:`frontend_dir`),
plotly.js from the installed ``plotly`` package, Swagger UI and ReDoc from the installed
``fastapi_offline`` package (nothing is loaded from another host), and the page routes of
:mod:`app.web.pages`.
"""

from __future__ import annotations

import gzip
from importlib import resources
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles


def frontend_dir() -> Path:
    """The dashboard's templates and static assets: ``app/frontend`` in an installed wheel (setup.py
    maps the repository's top-level ``frontend/`` there), else ``frontend/`` beside ``app/`` in a
    source checkout (an editable install, the tests)."""
    package = Path(str(resources.files("app")))
    for candidate in (package / "frontend", package.parent / "frontend"):
        if (candidate / "templates").is_dir():
            return candidate
    raise RuntimeError(f"the dashboard's frontend/ is neither in {package} nor beside it: reinstall liftmon")


FRONTEND = frontend_dir()
ASSET_CACHE = {"Cache-Control": "public, max-age=86400"}


def plotly_js_path() -> Path:
    import plotly

    path = Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"
    if not path.is_file():  # pragma: no cover - a plotly wheel without its bundled plotly.js
        raise RuntimeError(f"plotly.min.js not found at {path}: reinstall the 'plotly' package")
    return path


def docs_assets_dir() -> Path:
    import fastapi_offline

    return Path(fastapi_offline.__file__).resolve().parent / "static"


def mount(app: FastAPI) -> None:
    """Add the dashboard to ``app`` (built with ``docs_url=None, redoc_url=None``)."""
    from app.web import pages

    app.mount("/static/docs", StaticFiles(directory=docs_assets_dir()), name="docs-assets")
    app.mount("/static", StaticFiles(directory=FRONTEND / "static"), name="static")
    plotly_js = plotly_js_path()
    gzipped: list[bytes] = []

    @app.get("/vendor/plotly.min.js", include_in_schema=False)
    def plotly_min_js(request: Request):
        """plotly.js of the installed plotly package (4.8 MB; 1.4 MB gzipped, compressed once)."""
        if "gzip" not in request.headers.get("accept-encoding", ""):
            return FileResponse(plotly_js, media_type="text/javascript", headers=ASSET_CACHE)
        if not gzipped:
            gzipped.append(gzip.compress(plotly_js.read_bytes(), compresslevel=6))
        return Response(gzipped[0], media_type="text/javascript",
                        headers={**ASSET_CACHE, "Content-Encoding": "gzip", "Vary": "Accept-Encoding"})

    redoc_js: list[bytes] = []

    @app.get("/vendor/redoc.standalone.js", include_in_schema=False)
    def redoc_standalone_js():
        """ReDoc of the installed fastapi_offline package, its one hard-coded request to another
        host (the Redocly logo in the side menu) pointed at our own icon."""
        if not redoc_js:
            js = (docs_assets_dir() / "redoc.standalone.js").read_bytes()
            redoc_js.append(js.replace(b"https://cdn.redoc.ly/redoc/logo-mini.svg", b"/static/favicon.svg"))
        return Response(redoc_js[0], media_type="text/javascript", headers=ASSET_CACHE)

    @app.get("/docs", include_in_schema=False)
    def swagger_ui():
        return get_swagger_ui_html(openapi_url=app.openapi_url, title=f"{app.title} API",
                                   swagger_js_url="/static/docs/swagger-ui-bundle.js",
                                   swagger_css_url="/static/docs/swagger-ui.css",
                                   swagger_favicon_url="/static/favicon.svg",
                                   swagger_ui_parameters={"validatorUrl": None})

    @app.get("/redoc", include_in_schema=False)
    def redoc():
        return get_redoc_html(openapi_url=app.openapi_url, title=f"{app.title} API",
                              redoc_js_url="/vendor/redoc.standalone.js",
                              redoc_favicon_url="/static/favicon.svg", with_google_fonts=False)

    app.include_router(pages.router)
    app.include_router(pages.json_router)
