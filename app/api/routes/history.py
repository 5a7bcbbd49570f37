import csv
import io
import json
from typing import Any, Literal

from fastapi import APIRouter, Query, Response

from app.api.deps import StationDep, Viewer
from app.api.models import HistoryOut

router = APIRouter(tags=["history"])


@router.get("/history")
def history(station: StationDep, _: Viewer, limit: int = Query(100, ge=1, le=5000)) -> HistoryOut:
    """The steps of this session (before, predicted, measured, surprise) and the newest
    audit-log events."""
    return HistoryOut(steps=station.loop.history, audit=station.audit.events(limit=limit))


def _flat(row: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested record as one row: ``{"before": {"angle_deg": 1}}`` -> ``{"before.angle_deg": 1}``;
    lists as JSON."""
    out: dict[str, Any] = {}
    for key, value in row.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flat(value, name + "."))
        else:
            out[name] = json.dumps(value) if isinstance(value, list) else value
    return out


@router.get("/history.csv", response_class=Response, responses={200: {"content": {"text/csv": {}}}})
def history_csv(station: StationDep, _: Viewer, table: Literal["steps", "audit"] = "steps",
                limit: int = Query(5000, ge=1, le=100000)) -> Response:
    """The session's steps, or the newest audit-log events (oldest first), as a CSV file for a
    spreadsheet: nested fields as dotted columns (``before.angle_deg``), an event's detail as
    JSON."""
    if table == "steps":
        rows = [_flat(r) for r in station.loop.history]
    else:
        rows = [{**e, "detail": json.dumps(e["detail"])} for e in reversed(station.audit.events(limit=limit))]
    columns = list(dict.fromkeys(k for r in rows for k in r))
    text = io.StringIO()
    writer = csv.DictWriter(text, columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return Response(text.getvalue(), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="trussalign-{table}.csv"'})
