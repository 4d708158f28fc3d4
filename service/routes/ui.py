"""/ui: the calibration dashboard, static HTML + JS shipped in the package (service/ui, no CDN): a scan's
bird's-eye view with detections and their 95 % ellipses, the active calibration's reliability diagram,
per-variable ECE before / after, version lineage with activate / rollback (token typed by the user)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from ..errors import APIError

UI = Path(__file__).resolve().parents[1] / "ui"
ASSETS = {"app.js": "text/javascript"}

router = APIRouter(include_in_schema=False)


@router.get("/ui")
async def dashboard() -> FileResponse:
    return FileResponse(UI / "index.html", media_type="text/html")


@router.get("/ui/{asset}")
async def asset(asset: str) -> FileResponse:
    if asset not in ASSETS:
        raise APIError(404, "not_found", f"no dashboard file {asset!r}")
    return FileResponse(UI / asset, media_type=ASSETS[asset])
