import csv
import io
import json
from datetime import datetime, timezone
from typing import Any, Iterator, Literal

from fastapi import APIRouter, Query
from fastapi.responses import StreamingResponse

from app.api.deps import StationDep, Viewer
from app.api.models import HistoryOut
from app.audit import COLUMNS

router = APIRouter(tags=["history"])


@router.get("/history")
def history(station: StationDep, _: Viewer, limit: int = Query(100, ge=1, le=5000)) -> HistoryOut:
    """The steps of this session (before, predicted, measured, surprise) and the newest
    audit-log events."""
    return HistoryOut(steps=station.loop.history, audit=station.audit.events(limit=limit))


def _iso(ts: float) -> str:
    """A time as a spreadsheet reads it: ISO 8601, UTC, to the millisecond."""
    return datetime.fromtimestamp(ts, timezone.utc).isoformat(timespec="milliseconds")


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


@router.get("/history.csv", response_class=StreamingResponse, responses={200: {"content": {"text/csv": {}}}})
def history_csv(station: StationDep, _: Viewer, table: Literal["steps", "audit"] = "steps",
                limit: int = Query(5000, ge=1, le=100000)) -> StreamingResponse:
    """The session's steps, or the newest audit-log events (oldest first), as a CSV file for a
    spreadsheet: the time first (ISO 8601, UTC; ``ts`` beside it in seconds since the epoch),
    nested fields as dotted columns (``before.angle_deg``), an event's detail as JSON.
    Streamed a page at a time; a client that goes stops it."""
    if table == "steps":
        rows = [{"time": _iso(r["ts"]), **_flat(r)} for r in station.loop.history]
        pages: Iterator[list[dict]] = iter([rows])
        columns = list(dict.fromkeys(["time", *(k for r in rows for k in r)]))
    else:
        pages = ([{**e, "time": _iso(e["ts"]), "detail": json.dumps(e["detail"])} for e in page]
                 for page in station.audit.pages(limit))
        columns = ["time", *(c.strip() for c in COLUMNS.split(","))]

    def lines() -> Iterator[str]:
        text = io.StringIO()
        writer = csv.DictWriter(text, columns, lineterminator="\n")
        writer.writeheader()
        for page in pages:
            writer.writerows(page)
            yield text.getvalue()
            text.seek(0)
            text.truncate()
        if text.tell():
            yield text.getvalue()

    return StreamingResponse(lines(), media_type="text/csv",
                             headers={"Content-Disposition": f'attachment; filename="trussalign-{table}.csv"'})
