from fastapi import APIRouter, Response

from app.api.deps import StationDep, Viewer
from app.api.models import ViserOut

router = APIRouter(tags=["scene"])


@router.get("/scene.glb", response_class=Response, responses={200: {"content": {"model/gltf-binary": {}}}})
def scene_glb(station: StationDep, _: Viewer) -> Response:
    """The 3-D scene (beams, axes, light planes, stripe points, proposal arrows, ghosts,
    arm base frames) as binary glTF, metres, camera frame."""
    return Response(station.scene.glb(), media_type="model/gltf-binary",
                    headers={"Content-Disposition": "attachment; filename=trussalign-scene.glb"})


@router.get("/viser")
def viser_port(station: StationDep, _: Viewer) -> ViserOut:
    """Where the live 3-D view (viser) listens, or null without one; the page embeds it."""
    return ViserOut(port=station.viser[1] if station.viser else None)
