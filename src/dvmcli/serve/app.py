"""The estimator as a warm local web service: an ASGI app (Starlette) for uvicorn.

Endpoints (version 1):

- ``POST /v1/estimate``: multipart ``ref`` and ``query`` images and the fields of a pairs-file
  line as form fields holding their JSON values (``K=[[...],[...],[...]]``, ``bbox=[99,65,209,191]``;
  ``prompt`` as plain text), ``overlay=true`` for the drawn overlay inline as base64 PNG
  (``overlay_png_base64``). Answers the contract's result JSON.
- ``GET /v1/info`` (what ``dvm info`` says), ``GET /healthz``, ``GET /openapi.json`` and
  ``GET /docs`` (the same as a page), ``GET /`` (a page to try it: no build step, nothing from
  outside).

Errors are JSON ``{"error": "...", "field": NAME or null}`` with a 4xx status for bad input
(413 for a body over the upload limit, counted while it is read) and 503 with ``Retry-After``
when the estimator is busy and its queue is full. The app reads no path a client names (images
come as uploads, intrinsics and rotations as numbers) and writes nothing to disk.
"""

from __future__ import annotations

import asyncio
import base64
import hmac
import json
import re
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.datastructures import UploadFile
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response
from starlette.routing import Route

from dvmcli.errors import InputError

__all__ = ["FIELDS", "ServeConfig", "create_app"]

API = "v1"
# Form fields /v1/estimate takes: the two images, a pairs-file line's fields, and the overlay flag.
FIELDS = ("ref", "query", "id", "prompt", "K", "K_ref", "bbox", "ref_bbox", "ref_rotation", "ref_depth",
          "overlay")  # fmt: skip
_INLINE_K = re.compile(r"^\s*[-+0-9.eE]+(\s*,\s*[-+0-9.eE]+){3}\s*$")  # "fx,fy,cx,cy", never a path
PAGE = Path(__file__).with_name("page.html")


@dataclass(frozen=True)
class ServeConfig:
    """How the service takes requests (per worker process)."""

    max_upload_bytes: int = 20 * 1024 * 1024  # a request body beyond this is refused (413) as it is read
    queue_size: int = 8  # requests that may wait while the estimator runs one; beyond: 503
    retry_after_s: int = 2  # the Retry-After of a 503
    token: str | None = None  # a bearer token every endpoint but /healthz and / requires; None: none

    def __post_init__(self) -> None:
        if self.max_upload_bytes < 1:
            raise ValueError(f"max_upload_bytes must be positive, got {self.max_upload_bytes}")
        if self.queue_size < 0:
            raise ValueError(f"queue_size must be >= 0, got {self.queue_size}")
        if self.token is not None and not self.token.strip():
            raise ValueError("token is empty")


class _TooLarge(Exception):
    pass


def _error(status: int, message: str, field: str | None = None, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": message, "field": field}, status_code=status, headers=headers)


class _UploadLimit:
    """ASGI middleware: a body over ``limit`` bytes gets 413, judged by its Content-Length and,
    where that is absent or wrong, by counting the bytes as they arrive."""

    def __init__(self, app, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for k, v in scope.get("headers", ()):
            if k == b"content-length" and v.isdigit() and int(v) > self.limit:
                return await _error(413, f"request body over the {self.limit} byte limit")(
                    scope, receive, send
                )
        seen = 0

        async def counted():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooLarge
            return message

        started = False

        async def tracked(message):
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted, tracked)
        except _TooLarge:
            if not started:
                await _error(413, f"request body over the {self.limit} byte limit")(scope, receive, send)


class _FieldError(InputError):
    """Bad input in one form field (named in the error answer)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def _json_field(name: str, text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        raise _FieldError(name, f"{name}: not valid JSON: {text[:80]!r}") from None


def _parse_fields(form) -> tuple[dict, bool]:
    """The estimator's keyword arguments from the form (images excepted) and the overlay flag.
    Strings that could name a file are refused: the server reads no client-named path."""
    from dvmcli.io.intrinsics import parse_K
    from dvmcli.io.pairs import parse_box, parse_rotation

    kw: dict[str, Any] = {}
    for name in ("K", "K_ref"):
        if (text := form.get(name)) is not None:
            value = text if _INLINE_K.match(str(text)) else _json_field(name, str(text))
            if isinstance(value, str) and not _INLINE_K.match(value):
                raise _FieldError(
                    name, f"{name}: expected a 3x3 matrix, 9 numbers, an object or 'fx,fy,cx,cy'"
                )
            kw[name] = _field(name, parse_K, value, None, name)
    for name in ("bbox", "ref_bbox"):
        if (text := form.get(name)) is not None:
            value = _json_field(name, text) if str(text).lstrip().startswith("[") else str(text)
            kw[name] = _field(name, parse_box, value, name)
    if (text := form.get("ref_rotation")) is not None:
        value = _json_field("ref_rotation", str(text))
        if not isinstance(value, (list, dict)):
            raise _FieldError("ref_rotation", "ref_rotation: expected a 3x3 matrix or 9 numbers")
        kw["ref_rotation"] = _field("ref_rotation", parse_rotation, value)
    if (text := form.get("ref_depth")) is not None:
        try:
            kw["ref_depth"] = float(text)
        except ValueError:
            raise _FieldError("ref_depth", f"ref_depth: expected a number, got {str(text)[:40]!r}") from None
    if (text := form.get("prompt")) is not None:
        prompt = str(text)
        kw["prompt"] = prompt[1:-1] if len(prompt) > 1 and prompt[0] == prompt[-1] == '"' else prompt
    if (text := form.get("id")) is not None:
        kw["id"] = str(text)[:200]
    flag = str(form.get("overlay", "false")).strip().lower()
    if flag not in ("true", "false", "1", "0", "yes", "no"):
        raise _FieldError("overlay", f"overlay: expected true or false, got {flag[:20]!r}")
    return kw, flag in ("true", "1", "yes")


def _field(name: str, parse: Callable, *args):
    try:
        return parse(*args)
    except _FieldError:
        raise
    except InputError as exc:
        raise _FieldError(name, str(exc)) from None


def _overlay_png(query, ref, result: dict) -> str:
    import cv2

    from dvmcli.viz import draw_overlay

    ok, buf = cv2.imencode(".png", cv2.cvtColor(draw_overlay(query, ref, result), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding of the overlay failed")
    return base64.b64encode(buf.tobytes()).decode("ascii")


def create_app(make_estimator: Callable[[], Any], config: ServeConfig | None = None) -> Starlette:
    """The ASGI app. ``make_estimator()`` builds the estimator once, at start-up (so a worker
    answers its first request warm); requests run one at a time on it, up to
    ``config.queue_size`` waiting."""
    cfg = config or ServeConfig()
    state: dict[str, Any] = {"estimator": None, "waiting": 0}
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dvm-estimate")

    def authorised(request: Request) -> bool:
        if cfg.token is None:
            return True
        header = request.headers.get("authorization", "")
        return hmac.compare_digest(header.encode(), f"Bearer {cfg.token}".encode())

    def denied() -> JSONResponse:
        return _error(401, "missing or wrong bearer token (Authorization: Bearer TOKEN)", None,
                      {"WWW-Authenticate": "Bearer"})  # fmt: skip

    async def estimate(request: Request) -> Response:
        if not authorised(request):
            return denied()
        if not request.headers.get("content-type", "").startswith("multipart/form-data"):
            return _error(415, "send multipart/form-data with 'ref' and 'query' image files")
        try:
            form = await request.form(max_files=2, max_fields=len(FIELDS))
        except _TooLarge:
            raise
        except Exception as exc:  # the multipart parser's own errors: too many parts, a broken body
            return _error(400, f"cannot read the form: {exc}")
        try:
            for name in form.keys():
                if name not in FIELDS:
                    raise _FieldError(name, f"unknown field {name!r}; valid: {', '.join(FIELDS)}")
            from dvmcli.io.images import decode_image

            images = {}
            for name in ("ref", "query"):
                part = form.get(name)
                if not isinstance(part, UploadFile):
                    raise _FieldError(name, f"'{name}' must be an image file (multipart upload)")
                images[name] = _field(name, decode_image, await part.read(), name)
            kw, overlay = _parse_fields(form)
        except _FieldError as exc:
            return _error(400, str(exc), exc.field)
        finally:
            await form.close()
        if state["waiting"] > cfg.queue_size:
            return _error(503, "busy: every estimator is working and the queue is full", None,
                          {"Retry-After": str(cfg.retry_after_s)})  # fmt: skip
        state["waiting"] += 1
        try:
            loop = asyncio.get_running_loop()
            res = await loop.run_in_executor(
                pool, lambda: state["estimator"](images["ref"], images["query"], **kw)
            )
            out = res.to_dict()
            names = {"ref": form.get("ref"), "query": form.get("query")}
            for key, part in names.items():
                out[key] = Path(part.filename or key).name[:200] if isinstance(part, UploadFile) else key
            if overlay:
                out["overlay_png_base64"] = _overlay_png(images["query"], images["ref"], out)
        except InputError as exc:
            return _error(400, str(exc))
        except Exception as exc:  # never a traceback to the client; the estimate failed on our side
            return _error(500, f"estimation failed: {type(exc).__name__}: {exc}")
        finally:
            state["waiting"] -= 1
        return JSONResponse(out)

    async def info(request: Request) -> Response:
        if not authorised(request):
            return denied()
        from dvmcli.about import describe_installation

        est = state["estimator"]
        data = describe_installation()
        data["estimator"] = {"rotation": est.rotation.name, "weights": est.rotation.weights_name,
                             "sha256": est.rotation.sha256}  # fmt: skip
        data["serve"] = {"api": API, "max_upload_bytes": cfg.max_upload_bytes, "queue_size": cfg.queue_size}
        return JSONResponse(data)

    async def healthz(request: Request) -> Response:
        return JSONResponse({"status": "ok" if state["estimator"] is not None else "starting"})

    async def page(request: Request) -> Response:
        return HTMLResponse(PAGE.read_text(encoding="utf-8"))

    async def openapi(request: Request) -> Response:
        return JSONResponse(OPENAPI)

    async def docs(request: Request) -> Response:
        return HTMLResponse(_docs_page())

    async def startup() -> None:
        state["estimator"] = make_estimator()

    async def not_found(request: Request, exc) -> Response:
        return _error(
            getattr(exc, "status_code", 404), f"no such endpoint: {request.method} {request.url.path}"
        )

    from contextlib import asynccontextmanager

    @asynccontextmanager
    async def lifespan(app):
        await startup()
        yield
        pool.shutdown(wait=False, cancel_futures=True)

    routes = [
        Route(f"/{API}/estimate", estimate, methods=["POST"]),
        Route(f"/{API}/info", info, methods=["GET"]),
        Route("/healthz", healthz, methods=["GET"]),
        Route("/openapi.json", openapi, methods=["GET"]),
        Route("/docs", docs, methods=["GET"]),
        Route("/", page, methods=["GET"]),
    ]
    app = Starlette(routes=routes, lifespan=lifespan, exception_handlers={404: not_found, 405: not_found})
    app.add_middleware(_UploadLimit, limit=cfg.max_upload_bytes)
    return app


_FORM_PROPS = {
    "ref": {"type": "string", "format": "binary", "description": "reference image (PNG, JPEG, ...)"},
    "query": {"type": "string", "format": "binary", "description": "query image"},
    "id": {"type": "string", "description": "pair id, echoed in the result"},
    "prompt": {"type": "string", "description": "text naming the object, e.g. red mug"},
    "K": {
        "type": "string",
        "description": "query intrinsics as JSON: [[fx,0,cx],[0,fy,cy],[0,0,1]], 9 "
        "numbers or {fx,fy,cx,cy}; or 'fx,fy,cx,cy'",
    },  # fmt: skip
    "K_ref": {"type": "string", "description": "reference intrinsics, as K"},
    "bbox": {"type": "string", "description": "query box [x0,y0,x1,y1] in pixels (else: detected)"},
    "ref_bbox": {"type": "string", "description": "reference box (else: the reference is a crop)"},
    "ref_rotation": {"type": "string", "description": "R_r as a 3x3 JSON matrix, to report R_q"},
    "ref_depth": {"type": "number", "description": "reference object depth, for a metric translation"},
    "overlay": {"type": "boolean", "description": "also answer the overlay as base64 PNG"},
}
_ERR = {"description": "bad input", "content": {"application/json": {"schema": {"type": "object",
        "properties": {"error": {"type": "string"}, "field": {"type": ["string", "null"]}}}}}}  # fmt: skip
OPENAPI = {
    "openapi": "3.1.0",
    "info": {"title": "dvm serve", "version": API,
             "description": "Relative pose of an unseen object from one reference photo."},  # fmt: skip
    "paths": {
        f"/{API}/estimate": {"post": {
            "summary": "Estimate the pose of the object in the query relative to the reference",
            "requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
                "type": "object", "required": ["ref", "query"], "properties": _FORM_PROPS}}}},
            "responses": {"200": {"description": "the result JSON of the contract (CONTRACT.md), plus "
                                                 "overlay_png_base64 with overlay=true"},
                          "400": _ERR, "401": _ERR, "413": _ERR, "415": _ERR,
                          "503": {"description": "busy; retry after Retry-After seconds"}},
        }},
        f"/{API}/info": {"get": {"summary": "versions, backends and pretrained files (dvm info)",
                                 "responses": {"200": {"description": "JSON"}}}},
        "/healthz": {"get": {"summary": "liveness", "responses": {"200": {"description": "ok"}}}},
        "/": {"get": {"summary": "a page to try it", "responses": {"200": {"description": "HTML"}}}},
    },
}  # fmt: skip


def _docs_page() -> str:
    import html

    rows = []
    for path, ops in OPENAPI["paths"].items():
        for method, op in ops.items():
            fields = ""
            body = op.get("requestBody")
            if body:
                props = body["content"]["multipart/form-data"]["schema"]["properties"]
                items = [f"<li><code>{html.escape(k)}</code>: {html.escape(v['description'])}</li>"
                         for k, v in props.items()]  # fmt: skip
                fields = "<ul>" + "".join(items) + "</ul>"
            codes = ", ".join(op["responses"])
            head = f"<h2><code>{method.upper()} {html.escape(path)}</code></h2>"
            rows.append(f"{head}<p>{html.escape(op['summary'])} (answers {codes})</p>{fields}")
    return ("<!doctype html><meta charset=utf-8><title>dvm serve API</title>"
            "<style>body{font-family:sans-serif;max-width:50em;margin:2em auto}</style>"
            "<h1>dvm serve, API " + API + "</h1><p>The same as <a href=/openapi.json>/openapi.json</a>.</p>"
            + "".join(rows))  # fmt: skip
