"""The preview's web app (Starlette, served by uvicorn): the page, and a small JSON and PNG API over a
``PreviewSession``.

Routes::

    GET  /                       the page (static/index.html, app.js, style.css: plain JS, no build step)
    GET  /api/state              controls, values, counts, steps, error
    POST /api/scene              {"changes": [{"table", "key", "value"}]} -> state
    GET  /api/frame?step=T       the preview picture of step T (PNG); header X-Rebuilt: {stage: seconds}
    GET  /api/counts.png         the counts-over-steps plot
    GET  /api/map                the density map, float32 (ny, nx) in picture order; header X-Map-Shape: "ny,nx"
    POST /api/map?nx=&ny=        a painted map (float32, same layout) -> state
    POST /api/map/picture?name=  a picture file -> state
    POST /api/map/reset          the file's own [map] back -> state
    POST /api/save               {"path", "overwrite"} -> {"files"}
    POST /api/render             {"out", "overwrite"} -> the job's status;  GET /api/render: its status
    POST /api/render/cancel      stop it;  GET /api/render/files/NAME: its video, GIF or contact sheet

Handlers are async and run the session's work in Starlette's thread pool; the session serialises it. A refused
request answers 400 with {"error": one line}; anything unexpected answers 500 with its one line, and the
traceback goes to the terminal. Nothing a page sends stops the server.
"""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import threading
import webbrowser
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from cumuliform.preview.controls import CONTROLS, Control, control_specs
from cumuliform.preview.jobs import RESULT_FILES, RenderJob
from cumuliform.preview.session import PreviewSession, SessionError

__all__ = ["bind", "create_app", "serve"]

STATIC = Path(__file__).parent / "static"
PAGE_HEADER = "X-Cumuliform-Preview"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1", "[::1]")
MAX_UPLOAD_BYTES = 256 * 2**20
"""Largest map or picture the page may send (an 8192 x 8192 float32 map)."""

log = logging.getLogger("cumuliform.preview")


class _Refused(Exception):
    """A request the server refuses before the session sees it."""


def _api(handler: Callable[[Request], Awaitable[Any]]) -> Callable[[Request], Awaitable[Response]]:
    """JSON for what a handler returns; a refused request's one line with 400, anything else's with 500.

    A POST must carry the page's ``X-Cumuliform-Preview`` header: another site open in the same browser cannot
    send one without the server's consent (a CORS preflight this server never grants), so it cannot make the
    preview save files or start runs."""
    async def endpoint(request: Request) -> Response:
        if request.method == "POST" and request.headers.get(PAGE_HEADER) != "1":
            return JSONResponse({"error": f"refused: a POST needs the page's {PAGE_HEADER} header"},
                                status_code=403)
        try:
            result = await handler(request)
        except (SessionError, _Refused) as error:
            return JSONResponse({"error": str(error)}, status_code=400)
        except Exception as error:  # noqa: BLE001 - a bug must not stop the server; the terminal gets it whole
            log.exception("preview: %s %s failed", request.method, request.url.path)
            return JSONResponse({"error": f"internal error: {type(error).__name__}: {error}"}, status_code=500)
        return result if isinstance(result, Response) else JSONResponse(result)
    return endpoint


async def _json(request: Request) -> dict[str, Any]:
    try:
        body = json.loads(await request.body() or b"{}")
    except ValueError as error:
        raise _Refused(f"the request is not JSON ({error})") from None
    if not isinstance(body, dict):
        raise _Refused("the request must be a JSON object")
    return body


async def _bytes(request: Request) -> bytes:
    body = await request.body()
    if len(body) > MAX_UPLOAD_BYTES:
        raise _Refused(f"upload of {len(body):,} bytes: at most {MAX_UPLOAD_BYTES:,}")
    return body


def _int_param(request: Request, name: str) -> int:
    text = request.query_params.get(name, "")
    try:
        return int(text)
    except ValueError:
        raise _Refused(f"{name}={text!r}: expected a whole number") from None


def create_app(session: PreviewSession, controls: tuple[Control, ...] = CONTROLS, out_default: str | None = None,
               host: str = "127.0.0.1") -> Starlette:
    """The app for one session; ``controls``: the keys the page shows; ``out_default``: the render folder offered;
    ``host``: the address served. On a loopback address only requests naming it are answered (a page from another
    site that resolves its own name to 127.0.0.1, DNS rebinding, gets 400)."""
    specs = control_specs(controls)
    jobs: dict[str, RenderJob] = {}
    render_lock = threading.Lock()

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def state(request: Request) -> dict[str, Any]:
        result = await run_in_threadpool(session.state)
        return {**result, "controls": specs, "save_default": str(session.save_default()),
                "out_default": out_default or f"out/{session.scene.name}"}

    async def scene(request: Request) -> dict[str, Any]:
        changes = (await _json(request)).get("changes", [])
        if not isinstance(changes, list) or not all(isinstance(c, dict) and {"table", "key"} <= set(c)
                                                     for c in changes):
            raise _Refused('"changes" must be a list of {"table", "key", "value"}')
        return await run_in_threadpool(session.apply, [(c["table"], c["key"], c.get("value")) for c in changes])

    async def frame(request: Request) -> Response:
        png, rebuilt = await run_in_threadpool(session.frame, _int_param(request, "step"))
        return Response(png, media_type="image/png",
                        headers={"X-Rebuilt": json.dumps(rebuilt), "Cache-Control": "no-store"})

    async def counts(request: Request) -> Response:
        png = await run_in_threadpool(session.counts_png)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def map_get(request: Request) -> Response:
        picture = await run_in_threadpool(session.map_picture)
        return Response(picture.astype("<f4").tobytes(), media_type="application/octet-stream",
                        headers={"X-Map-Shape": f"{picture.shape[0]},{picture.shape[1]}",
                                 "Cache-Control": "no-store"})

    async def map_paint(request: Request) -> dict[str, Any]:
        nx, ny = _int_param(request, "nx"), _int_param(request, "ny")
        body = await _bytes(request)
        if nx < 1 or ny < 1 or len(body) != 4 * nx * ny:
            raise _Refused(f"a painted map of {nx} x {ny} cells is {4 * nx * ny:,} bytes of float32, got "
                           f"{len(body):,}")
        picture = np.frombuffer(body, dtype="<f4").reshape(ny, nx)
        return await run_in_threadpool(session.paint_map, picture)

    async def map_picture(request: Request) -> dict[str, Any]:
        body = await _bytes(request)
        return await run_in_threadpool(session.load_picture, body, request.query_params.get("name", "map.png"))

    async def map_reset(request: Request) -> dict[str, Any]:
        return await run_in_threadpool(session.reset_map)

    async def save(request: Request) -> dict[str, Any]:
        body = await _json(request)
        files = await run_in_threadpool(session.save, str(body.get("path", "")), bool(body.get("overwrite")))
        return {"files": [str(f) for f in files]}

    def start_render(out: Path, overwrite: bool) -> dict[str, Any]:
        with render_lock:
            running = jobs.get("job")
            if running is not None and running.status()["state"] == "running":
                raise SessionError(f"a render is running into {running.out}; cancel it first")
            scene_file, scene = session.save_for_run(out, overwrite)
            jobs["job"] = RenderJob(scene_file, out, scene.to_dict(), session.animation_steps(), overwrite)
            return jobs["job"].status()

    async def render_start(request: Request) -> dict[str, Any]:
        body = await _json(request)
        out = str(body.get("out", "")).strip()
        if not out:
            raise _Refused("render: give an output folder")
        return await run_in_threadpool(start_render, Path(out).expanduser(), bool(body.get("overwrite")))

    async def render_status(request: Request) -> dict[str, Any]:
        job = jobs.get("job")
        return {"state": "idle"} if job is None else await run_in_threadpool(job.status)

    async def render_cancel(request: Request) -> dict[str, Any]:
        job = jobs.get("job")
        if job is None:
            return {"state": "idle"}
        await run_in_threadpool(job.cancel)
        return job.status()

    async def render_file(request: Request) -> Response:
        job, name = jobs.get("job"), request.path_params["name"]
        if job is None or name not in RESULT_FILES or not (job.out / name).is_file():
            return JSONResponse({"error": f"{name}: no such file of the last render"}, status_code=404)
        return FileResponse(job.out / name, headers={"Cache-Control": "no-store"})

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette):
        yield
        job = jobs.get("job")
        if job is not None:  # no run outlives the preview; started again, it resumes from its finished frames
            job.cancel()

    routes = [
        Route("/", index),
        Route("/api/state", _api(state)),
        Route("/api/scene", _api(scene), methods=["POST"]),
        Route("/api/frame", _api(frame)),
        Route("/api/counts.png", _api(counts)),
        Route("/api/map", _api(map_get)),
        Route("/api/map", _api(map_paint), methods=["POST"]),
        Route("/api/map/picture", _api(map_picture), methods=["POST"]),
        Route("/api/map/reset", _api(map_reset), methods=["POST"]),
        Route("/api/save", _api(save), methods=["POST"]),
        Route("/api/render", _api(render_status)),
        Route("/api/render", _api(render_start), methods=["POST"]),
        Route("/api/render/cancel", _api(render_cancel), methods=["POST"]),
        Route("/api/render/files/{name}", _api(render_file)),
        Mount("/static", StaticFiles(directory=STATIC)),
    ]
    hosts = list(LOOPBACK_NAMES) if host in LOOPBACK_NAMES else ["*"]
    return Starlette(routes=routes, lifespan=lifespan,
                     middleware=[Middleware(TrustedHostMiddleware, allowed_hosts=hosts)])


def bind(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port`` (port 0: a free one); OSError if it cannot be had."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.listen(128)
    return sock


def serve(app: Starlette, sock: socket.socket, open_browser: bool = True) -> None:
    """Serve ``app`` on ``sock`` until Ctrl-C; open the page in the default browser once the server is up."""
    import uvicorn

    host, port = sock.getsockname()[:2]
    url = f"http://{'[' + host + ']' if ':' in host else host}:{port}/"
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", timeout_graceful_shutdown=5))
    if open_browser:
        def opener() -> None:
            while not server.started and not server.should_exit:
                threading.Event().wait(0.05)
            if server.started:
                webbrowser.open(url)
        threading.Thread(target=opener, daemon=True).start()
    server.run(sockets=[sock])
