from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response

from app.api.deps import Principal, StationDep, Viewer
from app.api.guard import limited
from app.api.models import ViserOut

router = APIRouter(tags=["scene"])


@router.get("/scene.glb", response_class=Response,
            responses={200: {"content": {"model/gltf-binary": {}}}, 429: {}, 503: {}})
async def scene_glb(station: StationDep, request: Request,
                    _: Annotated[Principal, Depends(limited("scene"))]) -> Response:
    """The 3-D scene (beams, axes, light planes, stripe points, proposal arrows, ghosts,
    arm base frames) as binary glTF, metres, camera frame. Made in the station's worker for
    heavy requests (503 when busy), at most two a second per token (429)."""
    glb = await request.app.state.heavy.run(station.scene.glb)
    return Response(glb, media_type="model/gltf-binary",
                    headers={"Content-Disposition": "attachment; filename=trussalign-scene.glb"})


@router.get("/viser")
def viser_port(station: StationDep, _: Viewer) -> ViserOut:
    """Where the live 3-D view (viser) listens, or null without one; the page embeds it."""
    return ViserOut(port=station.viser[1] if station.viser else None)
