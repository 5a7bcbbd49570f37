import asyncio
import re
from urllib.parse import urlsplit

from fastapi import APIRouter, HTTPException, Request, Response, WebSocket, WebSocketDisconnect

from app.api.deps import StationDep, Viewer, ws_principal, ws_refuse
from app.api.tokens import Role
from app.api.models import VIEW_ID, PaceIn, ViserOut, refusals
from app.scene3d import RELAY_HEADER

router = APIRouter(tags=["scene"])


@router.get("/scene.glb", response_class=Response,
            responses={200: {"content": {"model/gltf-binary": {}}}, **refusals(429, 503)})
async def scene_glb(station: StationDep, request: Request, _: Viewer) -> Response:
    """The 3-D scene (beams, axes, light planes, stripe points, proposal arrows, ghosts,
    arm base frames) as binary glTF, metres, camera frame. Made in the station's worker for
    heavy requests (503 when busy), one at a time and one every two seconds per token (429)."""
    glb = await request.app.state.heavy.run(station.scene.glb)
    return Response(glb, media_type="model/gltf-binary",
                    headers={"Content-Disposition": "attachment; filename=trussalign-scene.glb"})


@router.get("/viser")
async def viser_info(station: StationDep, _: Viewer) -> ViserOut:
    """Whether the live 3-D view runs, and its page: ``/viser/`` of this server, whose
    connection goes through ``/api/v1/viser/ws`` with the token (viser itself listens on
    loopback only)."""
    return ViserOut(port=station.viser[1] if station.viser else None, page="/viser/" if station.viser else None)


@router.post("/viser/pace", status_code=204, responses=refusals(404, 422))
async def viser_pace(body: PaceIn, request: Request, _: Viewer) -> Response:
    """Slow one open 3-D view's updates (``view``: the id its page gave the relay): the relay
    then passes viser's messages on in one batch at most every ``seconds`` (0: as they come),
    so that the browser renders the scene at most that often. A page without a GPU sets it
    while its own live image falls behind the station's frame rate."""
    paces = request.app.state.viser_paces
    if body.view not in paces:
        raise HTTPException(404, f"view {body.view!r}: no 3-D view of that id is open")
    paces[body.view] = body.seconds
    return Response(status_code=204)


async def _paced(upstream, send, pace) -> None:
    """Pass ``upstream``'s messages to ``send`` as they come, or, while ``pace()`` is above
    zero, gathered into one batch at most every ``pace()`` seconds (none dropped, in order)."""
    loop = asyncio.get_running_loop()
    last = float("-inf")
    while True:
        batch = [await upstream.recv()]
        # The pace is read again every quarter second: a faster one takes effect at once.
        while (left := last + pace() - loop.time()) > 0:
            try:
                batch.append(await asyncio.wait_for(upstream.recv(), min(left, 0.25)))
            except TimeoutError:
                pass
        for message in batch:
            await send(message)
        last = loop.time()


@router.websocket("/viser/ws")
async def viser_ws(ws: WebSocket) -> None:
    """The 3-D view's connection, relayed to viser on loopback: a viewer token, and a
    browser's Origin the same as this server's Host (a page of another site is refused).
    ``view`` (optional): the id by which ``POST /viser/pace`` slows this view's updates."""
    import websockets

    protocols = [p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    asked = protocols[0] if protocols else None
    try:
        ws_principal(ws, Role.VIEWER)
    except HTTPException as exc:
        await ws_refuse(ws, 4401 if exc.status_code == 401 else 4403, str(exc.detail), asked)
        return
    origin, host = ws.headers.get("origin"), ws.headers.get("host")
    if origin is not None and urlsplit(origin).netloc != host:
        await ws_refuse(ws, 4403, f"origin {origin} is not this station ({host})", asked)
        return
    station = ws.app.state.station
    if not station.viser:
        await ws_refuse(ws, 4404, "no 3-D view runs", asked)
        return
    try:
        upstream = await websockets.connect(f"ws://127.0.0.1:{station.viser[1]}", subprotocols=protocols or None,
                                            max_size=None, compression=None,
                                            additional_headers={RELAY_HEADER: station.scene.secret})
    except OSError as exc:
        await ws_refuse(ws, 1011, f"3-D view unreachable: {exc}", asked)
        return
    await ws.accept(subprotocol=upstream.subprotocol)
    paces = ws.app.state.viser_paces
    view = ws.query_params.get("view", "")
    view = view if re.fullmatch(VIEW_ID, view) and view not in paces else f"relay-{id(ws)}"
    paces[view] = 0.0

    async def send(message) -> None:
        await (ws.send_bytes(message) if isinstance(message, bytes) else ws.send_text(message))

    async def down() -> None:
        await _paced(upstream, send, lambda: paces.get(view, 0.0))

    async def up() -> None:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            await upstream.send(message["bytes"] if message.get("bytes") is not None else message["text"])

    tasks = [asyncio.ensure_future(down()), asyncio.ensure_future(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    except (WebSocketDisconnect, websockets.ConnectionClosed):
        pass
    finally:
        for t in tasks:
            t.cancel()
        paces.pop(view, None)
        await upstream.close()
