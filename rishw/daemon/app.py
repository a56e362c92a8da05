"""The daemon's HTTP JSON API (FastAPI), its event stream and its run files.

Every error is one JSON line, {"error": "..."}, with a 4xx that says whose it is: 400 a body
that is not JSON, 401 no or a wrong token, 404 no such item or file, 413 a body over
MAX_BODY, 422 a session that would not run (unknown key, angles outside the soft limits, an
unknown plan...). A rotation cannot be paused and resumed as the same measurement, so there is
no pause: stop the queue (the running session completes) or abort (it ends, turntable stopped).
"""

from __future__ import annotations

import asyncio
import hmac
import json
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, StreamingResponse

from rishw import store
from rishw.daemon import queue as q
from rishw.errors import ConfigError, RishwError

MAX_BODY = 256 * 1024
STATUS_PAGE = Path(__file__).with_name("status_page.html")
KEEPALIVE_S = 15.0


class ApiError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def make_app(daemon, token: str | None = None) -> FastAPI:
    """daemon: the service (queue, worker, monitor, hub, runs_root, status()). token: every request
    needs it as a bearer token (the TCP listener); None on the Unix socket (its mode is the guard)."""
    app = FastAPI(title="rishw daemon", version="1", summary="Measured RIS beam-tracking runs, queued")

    @app.middleware("http")
    async def guard(request: Request, call_next):
        if token is not None and request.url.path != "/":  # the page holds no data; its calls carry the token
            given = request.headers.get("authorization", "")
            if not hmac.compare_digest(given.encode(), f"Bearer {token}".encode()):
                return _error(401, "no or a wrong bearer token: give the one in the daemon's --token-file")
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY):
            return _error(413, f"request body over {MAX_BODY} bytes")
        return await call_next(request)

    @app.exception_handler(ApiError)
    async def api_error(request: Request, exc: ApiError):
        return _error(exc.status, str(exc))

    @app.exception_handler(ConfigError)
    async def session_error(request: Request, exc: ConfigError):
        return _error(422, str(exc))

    @app.exception_handler(RishwError)
    async def run_error(request: Request, exc: RishwError):  # a damaged run directory: say which file
        return _error(500, str(exc))

    async def body(request: Request) -> dict:
        raw = b""
        async for chunk in request.stream():
            raw += chunk
            if len(raw) > MAX_BODY:
                raise ApiError(413, f"request body over {MAX_BODY} bytes")
        if not raw:
            return {}
        try:
            data = json.loads(raw)
        except (ValueError, RecursionError):  # not JSON, not UTF-8, nested too deep, an integer too long
            raise ApiError(400, "the request body must be JSON (nested at most a few hundred deep)") from None
        if not isinstance(data, dict):
            raise ApiError(400, "the request body must be a JSON object")
        return data

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def status_page():
        """The status page (with --listen, open http://HOST:PORT/#token=TOKEN)."""
        return HTMLResponse(STATUS_PAGE.read_text())

    @app.get("/status")
    def status():
        return daemon.status()

    @app.get("/queue")
    def get_queue():
        return daemon.queue.snapshot() | {"state": "running" if daemon.worker.running_queue else "stopped",
                                          "stopped_because": daemon.worker.stopped_because}

    @app.post("/queue", status_code=201)
    async def add(request: Request):
        data = await body(request)
        position = data.pop("position", None)
        if position is not None and (isinstance(position, bool) or not isinstance(position, int) or position < 0):
            raise ApiError(422, "position must be a whole number >= 0 (0: the front)")
        spec = q.spec_of(data)
        daemon.check(spec)
        return daemon.queue.add(spec, position).to_json()

    @app.delete("/queue/{item_id}")
    def remove(item_id: str):
        return _item(lambda: daemon.queue.remove(item_id), item_id)

    @app.post("/queue/{item_id}/move")
    async def move(item_id: str, request: Request):
        position = (await body(request)).get("position")
        if isinstance(position, bool) or not isinstance(position, int) or position < 0:
            raise ApiError(422, "give {\"position\": N}, a whole number >= 0 (0: the front)")
        return _item(lambda: daemon.queue.move(item_id, position), item_id)

    @app.post("/queue/clear")
    def clear():
        return {"removed": daemon.queue.clear()}

    @app.post("/queue/start")
    def start():
        daemon.worker.start_queue()
        return get_queue()

    @app.post("/queue/stop")
    def stop():
        daemon.worker.stop_queue("stopped by request")
        return get_queue()

    @app.post("/abort")
    def abort():
        return {"aborted": daemon.worker.abort("aborted")}

    @app.post("/estop")
    async def estop():
        return await asyncio.get_running_loop().run_in_executor(None, daemon.worker.estop)

    @app.get("/history")
    def history():
        with daemon.queue.lock:
            return {"items": [i.to_json() for i in daemon.queue.history]}

    @app.get("/runs")
    def runs():
        return {"runs": [r | {"name": Path(r["path"]).name} for r in store.list_runs(daemon.runs_root)]}

    @app.get("/runs/{name}")
    def run(name: str):
        path = _run_dir(daemon.runs_root, name)
        found = store.read_run(path)
        return {"name": name, "finished": found["finished"], "summary": found["summary"],
                "metadata": found["metadata"], "files": sorted(p.name for p in path.iterdir() if p.is_file())}

    @app.get("/runs/{name}/{file}")
    def run_file(name: str, file: str):
        path = _run_dir(daemon.runs_root, name) / file
        if "/" in file or "\0" in file or file.startswith(".") or not path.is_file():
            raise ApiError(404, f"run {name} has no file {file!r}")
        return FileResponse(path)

    @app.get("/events")
    async def events(request: Request):
        """Server-Sent Events: the recent ones first, then each as it happens."""
        hub = daemon.hub
        subscription, recent = hub.subscribe()

        async def stream():
            try:
                for event in recent:
                    yield _sse(event | {"replayed": True})  # from before this stream began
                while not await request.is_disconnected():
                    try:
                        event = await asyncio.wait_for(subscription.get(), KEEPALIVE_S)
                    except asyncio.TimeoutError:
                        yield ": keepalive\n\n"
                        continue
                    if event is None:  # the daemon is stopping
                        return
                    yield _sse(event)
            finally:
                hub.unsubscribe(subscription)
        return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})

    return app


def _sse(event: dict) -> str:
    return f"id: {event['id']}\nevent: {event['type']}\ndata: {json.dumps(event, default=str)}\n\n"


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _item(fn, item_id: str):
    try:
        return fn().to_json()
    except KeyError:
        raise ApiError(404, f"no queued item {item_id!r} (GET /queue lists them; a running one is aborted with "
                            f"POST /abort)") from None


def _run_dir(root: Path, name: str) -> Path:
    if "\0" in name:  # no path holds one (resolve() raises)
        raise ApiError(404, f"no run {name!r} (GET /runs lists them)")
    path = (root / name).resolve()
    if path.parent != root.resolve() or not (path / "events.jsonl").exists():
        raise ApiError(404, f"no run {name!r} (GET /runs lists them)")
    return path
