"""The FastAPI application: REST under /api/v1, the stream, and the operator page."""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from app.api.deps import Tokens, Viewer
from app.api.hub import FrameHub
from app.api.routes import (calibration, estop, frames, history, measure, measurement, moves, proposal, scene,
                            settings, status)

ROUTES = (status, measurement, proposal, moves, estop, history, settings, frames, measure, scene, calibration)
from app.station import Station

STATIC = Path(__file__).resolve().parents[2] / "static"


def create_app(station: Station, tokens: Tokens, scene_view, *, viser_port: int | None = None) -> FastAPI:
    """The app for a started station. ``scene_view`` provides ``glb()`` (and the live viser view)."""
    hub = FrameHub(station)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        hub.start(asyncio.get_running_loop())
        yield
        hub.stop()

    app = FastAPI(title="trussalign", version="1", lifespan=lifespan,
                  description="Structured-light station that brings two beams onto one axis. "
                              "Bearer tokens: viewer (read), operator (approve, reject, mode, e-stop release), "
                              "admin (config). The e-stop accepts any valid token.")
    app.state.station, app.state.tokens, app.state.hub, app.state.scene = station, tokens, hub, scene_view
    app.state.viser_port = viser_port
    for module in ROUTES:
        app.include_router(module.router, prefix="/api/v1")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    @app.get("/calibrate", include_in_schema=False)
    def calibrate_page() -> FileResponse:
        return FileResponse(STATIC / "calibrate.html", headers={"Cache-Control": "no-store"})

    @app.get("/api/v1/viser", tags=["scene"])
    def viser_port_info(_: Viewer) -> dict:
        """Where the live 3-D view (viser) listens; the page embeds it."""
        return {"port": app.state.viser_port}

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app
