"""The labelling web app: the next queued pair as two clips side by side, and four answers.

Security, because the page can change a trial's labels:

* every request carries the run's token (query ``token=`` or the cookie the first such request sets; compared in
  constant time), else 403 — a token in the URL is what Jupyter does for the same problem (a local server that
  any page in the browser could otherwise reach; https://jupyter-server.readthedocs.io/en/latest/operators/security.html);
* a POST must also come from this page: its ``Origin`` must be the server's own (OWASP's CSRF cheat sheet,
  "Verifying Origin With Standard Headers"), and its body JSON (a cross-site form cannot send one without a
  CORS preflight, which this app never answers);
* the cookie is HttpOnly and SameSite=Strict, the page cannot be framed, and scripts come from this server only
  (Content-Security-Policy);
* the only write is an answer to a queued, unanswered pair (:meth:`LabelQueue.answer`); nothing else is writable.
"""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import Any, Callable

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response

from flora.errors import DataError
from flora.preferences.label_queue import LABELS, LabelQueue
from labelling.clips import ClipCache
from labelling.page import PAGE, SCRIPT, STYLE

COOKIE = "flora_label_token"
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; media-src 'self'; frame-ancestors 'none'; base-uri 'none'",
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    # the token may be in the URL: never send it to another origin. Not no-referrer: under it a browser sends
    # "Origin: null" on the page's own POSTs (Fetch standard, "serializing a request origin"), which the
    # same-Origin check must refuse
    "Referrer-Policy": "same-origin",
    "Cache-Control": "no-store",
}


def style_description(style: str) -> str:
    """The first paragraph of the style's docstring in the style registry (flora.envs.styles.STYLES)."""
    if not style:
        return ""
    from flora.envs.styles import STYLES

    doc = (STYLES[style].__doc__ or "") if style in STYLES else ""
    text = " ".join(doc.strip().split("\n\n")[0].split())
    prefix = f"``{style}``:"  # the registry's docstrings open with their own name
    return text[len(prefix):].strip().replace("``", "") if text.startswith(prefix) else text.replace("``", "")


PREFETCH = 3  # pairs rendered ahead of the one shown: a clip takes seconds to render, an answer about as long


def create_app(queue: LabelQueue, token: str, study: str = "",
               clip: Callable[[dict[str, Any], str], Path | None] | None = None,
               prefetch: Callable[[dict[str, Any]], None] | None = None) -> FastAPI:
    """The app over ``queue``. ``study`` '' = the most recently opened study (looked up per request, so a server
    started before its trial finds it). ``clip(segment, side)`` returns the MP4 of one side of a queued pair, or
    None where it cannot be rendered (a bank without physics states); ``prefetch(segment)`` starts rendering a
    pair's clips without waiting for them (called for the pairs queued behind the one shown)."""
    app = FastAPI(title="flora labelling", docs_url=None, redoc_url=None, openapi_url=None)

    def current_study() -> str | None:
        if study:
            return study
        names = queue.studies()
        return names[0] if names else None

    @app.middleware("http")
    async def guard(request: Request, call_next: Any) -> Response:
        given = request.query_params.get("token") or request.cookies.get(COOKIE) or ""
        if not secrets.compare_digest(given.encode(), token.encode()):
            return _refuse("a valid token is required: open the URL `flora label serve` printed")
        if request.method not in ("GET", "HEAD", "POST"):
            return _refuse("only GET and POST are served")
        if request.method == "POST":
            origin = request.headers.get("origin", "")
            host = request.headers.get("host", "")
            if not host or origin != f"{request.url.scheme}://{host}":
                return _refuse(f"cross-origin POST refused (Origin {origin or 'missing'})")
            if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
                return _refuse("answers are JSON")
        response: Response = await call_next(request)
        response.headers.update(SECURITY_HEADERS)
        if request.query_params.get("token"):
            response.set_cookie(COOKIE, token, httponly=True, samesite="strict", path="/")
        return response

    @app.get("/")
    def page() -> HTMLResponse:
        return HTMLResponse(PAGE)

    @app.get("/app.css")
    def style() -> Response:
        return Response(STYLE, media_type="text/css")

    @app.get("/app.js")
    def script() -> Response:
        return Response(SCRIPT, media_type="text/javascript")

    @app.get("/api/state")
    def state(annotator: str = "") -> JSONResponse:
        """The study's counts and the pair to show ``annotator`` next (gold pairs are shown to every annotator once,
        so who asks matters; the page sends its name)."""
        name = current_study()
        try:
            info = queue.study_info(name) if name is not None else None
        except DataError:  # the named study's trial has not opened it yet
            info = None
        if info is None:
            return JSONResponse({"study": name, "pair": None})
        p = queue.next_pair(info["study"], annotator.strip()[:100])
        if prefetch is not None:
            for ahead in queue.upcoming(info["study"], PREFETCH + 1):
                if p is None or ahead.pair_id != p.pair_id:
                    prefetch(ahead.segment)
        pair = None
        if p is not None:
            pair = {"pair_id": p.pair_id, "round": p.round, "index": p.index, "segment": _shown(p.segment),
                    "clips": clip is not None and ClipCache.renderable(p.segment)}
        return JSONResponse({**info, "description": style_description(info["style"]), "pair": pair})

    @app.post("/api/answer")
    async def answer(request: Request) -> JSONResponse:
        try:
            body = await request.json()
        except ValueError:
            return JSONResponse({"error": "the body is not JSON"}, status_code=400)
        if not isinstance(body, dict):
            return JSONResponse({"error": "the body must be a JSON object"}, status_code=400)
        pid, label, who = body.get("pair_id"), body.get("label"), body.get("annotator")
        if not isinstance(who, str) or not who.strip() or len(who) > 100:
            return JSONResponse({"error": "annotator: a name of 1-100 characters"}, status_code=400)
        if label not in LABELS:
            return JSONResponse({"error": f"label must be one of {list(LABELS)}"}, status_code=400)
        if not isinstance(pid, str) or queue.pair(pid) is None:
            return JSONResponse({"error": "no such queued pair"}, status_code=404)
        try:
            stored = queue.answer(pid, label, who.strip())
        except DataError as exc:
            return JSONResponse({"error": str(exc)}, status_code=400)
        if not stored:
            return JSONResponse({"error": "this pair is already answered (or timed out)"}, status_code=409)
        return JSONResponse({"ok": True})

    @app.get("/clip/{pid}/{side}.mp4")
    def clip_file(pid: str, side: str) -> Response:
        p = queue.pair(pid)
        if p is None or side not in ("first", "second") or clip is None:
            return JSONResponse({"error": "no such clip"}, status_code=404)
        path = clip(p.segment, side)
        if path is None:
            return JSONResponse({"error": "this bank stores no physics states: no clip"}, status_code=404)
        return FileResponse(path, media_type="video/mp4")

    return app


def _shown(segment: dict[str, Any]) -> dict[str, Any]:
    """The pair as the page gets it: without inline qpos (tens of KB a pair, and only the clip renderer reads it)."""
    return {k: ({kk: vv for kk, vv in v.items() if kk != "qpos"} if isinstance(v, dict) else v)
            for k, v in segment.items()}


def _refuse(reason: str) -> Response:
    return JSONResponse({"error": reason}, status_code=403, headers=SECURITY_HEADERS)
