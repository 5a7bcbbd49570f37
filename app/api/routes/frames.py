import asyncio

from fastapi import APIRouter, HTTPException, Response, WebSocket, WebSocketDisconnect

from app.api.deps import HubDep, StationDep, Viewer, ws_principal, ws_refuse
from app.api.tokens import Role
from app.api.models import refusals

router = APIRouter(tags=["frames"])


@router.get("/frame.jpg", response_class=Response, responses={200: {"content": {"image/jpeg": {}}}, **refusals(503)})
def frame_jpg(hub: HubDep, _: Viewer) -> Response:
    """The latest annotated frame."""
    pub = hub.current()
    if pub is None:
        raise HTTPException(503, "no frame yet")
    return Response(pub.jpeg, media_type="image/jpeg",
                    headers={"X-Frame-Id": str(pub.meta["frame_id"]), "Cache-Control": "no-store"})


@router.get("/frame.png", response_class=Response, responses={200: {"content": {"image/png": {}}}, **refusals(503)})
def frame_png(station: StationDep, hub: HubDep, _: Viewer) -> Response:
    """The latest captured frame as the camera gave it (not annotated), lossless: for
    ``trussalign measure`` or a bug report."""
    measured = station.frames.latest
    if measured is None or measured.frame is None:
        raise HTTPException(503, "no frame yet")
    return Response(hub.png(measured), media_type="image/png",
                    headers={"X-Frame-Id": str(measured.frame_id), "Cache-Control": "no-store",
                             "Content-Disposition": f'attachment; filename="frame-{measured.frame_id}.png"'})


@router.websocket("/stream")
async def stream(ws: WebSocket) -> None:
    """Per frame, a JSON text message (frame id, capture time, measurement, station status,
    open proposal) followed by a binary message: the annotated JPEG. The client answers each
    JPEG with a text message (``"ack"``) when it has shown it; the next frame is the newest
    at that moment. ``?token=`` required."""
    try:
        ws_principal(ws, Role.VIEWER)
    except HTTPException as exc:
        await ws_refuse(ws, 4401 if exc.status_code == 401 else 4403, str(exc.detail))
        return
    await ws.accept()
    hub = ws.app.state.hub
    version = 0
    hub.watchers += 1  # on the event loop only
    try:
        while True:
            pub = await hub.next(version)
            version = pub.version
            text = hub.message(pub)
            await ws.send_text(text)
            await ws.send_bytes(pub.jpeg)
            # Flow control: the next frame goes out when the client has shown this one,
            # so a slow client gets fewer, fresh frames instead of a growing backlog.
            try:
                await asyncio.wait_for(ws.receive_text(), timeout=5.0)
            except asyncio.TimeoutError:
                pass
    except (WebSocketDisconnect, RuntimeError, asyncio.CancelledError):
        return
    finally:
        hub.watchers -= 1
