"""The FastAPI application: REST under /api/v1, the stream, and the operator page."""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager
from pathlib import Path

import fastapi_offline
from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from app.api.tokens import Tokens
from app.api.guard import HeavyWork, HostCheck, RateGuard, RequestGuard, SecurityHeaders, rate_limits
from app.api.hub import FrameHub
from app.api.models import refusals
from app.api.status import status_of
from app.api.routes import (arms, calibration, estop, frames, history, measure, measurement, moves, proposal, scene,
                            settings, status)
from app.audit import AuditError
from app.refusals import Conflict, Locked, NotFound
from app.station import Station
from vision.calibration.calibrate import CalibrationRefused

ROUTES = (status, measurement, proposal, moves, arms, estop, history, settings, frames, measure, scene, calibration)

STATIC = Path(__file__).resolve().parents[2] / "static"
# Swagger UI's files, as the fastapi-offline package ships them (no CDN at run time).
DOCS_ASSETS = Path(fastapi_offline.__file__).parent / "static"

# How each typed refusal of the station reads over HTTP: one place, not a try block per route.
ERROR_STATUS = {NotFound: 404, Conflict: 409, Locked: 423, CalibrationRefused: 422, AuditError: 503}

# Every route may answer these (the token's check, the values' validation, the rate limit;
# the e-stop and the status are never limited).
COMMON_ERRORS = refusals(401, 403, 422, 429)
UNLIMITED_ERRORS = refusals(401, 403, 422)


def create_app(station: Station, tokens: Tokens, *, hosts: frozenset[str] | None = None) -> FastAPI:
    """The app for a started station; it attaches the stream's hub to it (stopped with it).
    ``hosts``: the names it may be reached by (``Host``), or None for any."""

    heavy = HeavyWork()
    hub = FrameHub(frames=station.frames, loop=station.loop, camera=station.calibration.camera,
                   status=lambda: status_of(station, hub))
    station.attach(hub)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        hub.bind(asyncio.get_running_loop())
        yield
        heavy.close()

    app = FastAPI(title="trussalign", version="1", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Structured-light station that brings two beams onto one axis. "
                              "Bearer tokens: viewer (read), operator (approve, reject, mode, e-stop release), "
                              "admin (config). The e-stop accepts any valid token.")
    app.state.station, app.state.tokens, app.state.heavy, app.state.hub = station, tokens, heavy, hub
    app.state.limits = rate_limits()
    app.state.viser_paces = {}  # each open 3-D view's pace, by its page's id (routes/scene.py)
    app.add_middleware(RateGuard, tokens=lambda: app.state.tokens, limits=lambda: app.state.limits)
    app.add_middleware(RequestGuard, tokens=lambda: app.state.tokens)
    app.add_middleware(SecurityHeaders)
    if hosts is not None:
        app.add_middleware(HostCheck, allowed=hosts)  # added last: the outermost, run first
    for module in ROUTES:
        app.include_router(module.router, prefix="/api/v1",
                           responses=UNLIMITED_ERRORS if module in (estop, status) else COMMON_ERRORS)

    for error, code in ERROR_STATUS.items():
        async def refuse(request: Request, exc: Exception, code: int = code) -> JSONResponse:
            return JSONResponse({"detail": str(exc)}, status_code=code)

        app.add_exception_handler(error, refuse)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # One error shape everywhere (ErrorOut): the fields named, in words.
        where = lambda e: ".".join(str(p) for p in e["loc"] if p != "body")  # noqa: E731
        return JSONResponse({"detail": "; ".join(f"{where(e)}: {e['msg']}" for e in exc.errors())}, status_code=422)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    # The API page's own assets, served by the station (a network without internet has no CDN).
    app.mount("/docs-static", StaticFiles(directory=DOCS_ASSETS), name="docs-static")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=app.openapi_url, title="trussalign API",
                                   swagger_js_url="/docs-static/swagger-ui-bundle.js",
                                   swagger_css_url="/docs-static/swagger-ui.css",
                                   swagger_favicon_url="/docs-static/favicon.png")

    @app.get("/viser/", include_in_schema=False)
    def viser_page() -> FileResponse:
        # viser's own client (one self-contained page); ?websocket= points it at the relay.
        import viser

        return FileResponse(Path(viser.__file__).parent / "client" / "build" / "index.html",
                            headers={"Cache-Control": "no-store"})

    @app.get("/calibrate", include_in_schema=False)
    def calibrate_page() -> FileResponse:
        return FileResponse(STATIC / "calibrate.html", headers={"Cache-Control": "no-store"})

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app
