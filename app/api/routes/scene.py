from fastapi import APIRouter, Request, Response

from app.api.deps import Viewer

router = APIRouter(tags=["scene"])


@router.get("/scene.glb", response_class=Response, responses={200: {"content": {"model/gltf-binary": {}}}})
def scene_glb(request: Request, _: Viewer) -> Response:
    """The 3-D scene (beams, axes, light planes, stripe points, proposal arrows, ghosts,
    arm base frames) as binary glTF, metres, camera frame."""
    return Response(request.app.state.scene.glb(), media_type="model/gltf-binary",
                    headers={"Content-Disposition": "attachment; filename=trussalign-scene.glb"})
