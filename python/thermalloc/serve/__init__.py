"""Many cameras served by Ray Serve, with dynamic batching of concurrent requests.

    from ray import serve
    import thermalloc.serve
    serve.run(thermalloc.serve.app("model.safetensors", replicas=2), route_prefix="/")

Routes: ``POST /pose`` (a PNG or TIFF body, or raw pixels with ``?width=&height=&dtype=uint16|
uint8``) answers ``{"x": …, "qw": …, …, "batch": n}``, n the frames its engine call posed;
``POST /poses`` takes a multipart body (a PNG/TIFF a part) or a JSON list (base64 PNG/TIFF
strings, or ``{"data": base64, "width":, "height":, "dtype":}`` raw) and answers a list;
``GET /healthz`` (``{"status": "ok"}`` to anyone; the device, batch, frames posed and body
bytes read with the token). Concurrent requests are batched by ``@serve.batch`` up to the
engine's capacity. Bodies are parsed and decoded in worker threads, off the replica's event
loop. Bad input answers 400 with the engine's message, a body over ``max_body_bytes`` 413, a
frame whose header says more than ``max_pixels`` 413 before any pixel is allocated, a request
whose frames decode to more than ``max_request_pixels`` together 413, and with a
token set a request without ``Authorization: Bearer <token>`` (the scheme in any case) 401,
its body unread and no engine work done. Without a token anyone who reaches the port can use
the engine: ``app`` warns, and the command refuses a non-loopback address unless told
``--insecure``.
Needs the ``ray`` extra: ``pip install "thermalloc[ray]"``.
"""

import asyncio
import base64
import binascii
import hmac
import json
import logging
import os
import resource
from email import policy
from email.parser import BytesParser
from typing import Optional, Union

import numpy as np
from ray import serve
from starlette.requests import Request
from starlette.responses import JSONResponse

import thermalloc

log = logging.getLogger("thermalloc.serve")

POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
DEFAULT_MAX_BODY = 64 << 20
RAW_DTYPES = {"uint16": np.dtype("<u2"), "uint8": np.dtype("u1")}


class BadRequest(Exception):
    """A request answered with its status and message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


# What the engine raises for a frame it refuses: a 400 for that frame's request.
REFUSED = (thermalloc.ThermallocError, ValueError, TypeError)


def raw_frame(body: bytes, width, height, dtype, max_pixels=thermalloc.DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Raw row-major pixels as a frame, or why they are not one."""
    if dtype not in RAW_DTYPES:
        raise BadRequest(400, f"dtype {dtype!r}: expected uint16 or uint8")
    try:
        w, h = int(width), int(height)
    except (TypeError, ValueError):
        raise BadRequest(400, f"width {width!r} and height {height!r}: expected integers")
    if w < 1 or h < 1:
        raise BadRequest(400, f"a {w}×{h} frame has no pixels")
    if w * h > max_pixels:
        raise BadRequest(413, f"a {w}×{h} frame is {w * h} pixels, over the budget of {max_pixels}")
    kind = RAW_DTYPES[dtype]
    if len(body) != w * h * kind.itemsize:
        raise BadRequest(
            400,
            f"{len(body)} bytes of raw pixels: a {w}×{h} {dtype} frame is "
            f"{w * h * kind.itemsize} bytes",
        )
    return np.frombuffer(body, dtype=kind).reshape(h, w).astype(kind.newbyteorder("="))


def encoded_frame(data: bytes, name: str, max_pixels=thermalloc.DEFAULT_MAX_PIXELS) -> np.ndarray:
    """A PNG, TIFF, FFF or radiometric JPEG's pixels; a header of more than `max_pixels` a 413
    (nothing allocated), anything else wrong a 400 with the engine's message."""
    try:
        return thermalloc.decode(data, name=name, max_pixels=max_pixels)
    except thermalloc.FrameTooLargeError as e:
        raise BadRequest(413, str(e))
    except REFUSED as e:
        raise BadRequest(400, str(e))


class PixelBudget:
    """A request's pixels: each frame within `per_frame`, all of them within `per_request`."""

    def __init__(self, per_frame: int, per_request: int):
        self.per_frame, self.left = per_frame, per_request
        self.per_request = per_request

    def frame(self) -> int:
        """The most pixels the next frame may have."""
        return min(self.per_frame, self.left)

    def take(self, frame: np.ndarray) -> np.ndarray:
        self.left -= frame.size
        return frame

    def refused(self, e: BadRequest) -> BadRequest:
        """A 413 of a frame over what is left of the request's budget says so."""
        if e.status == 413 and self.left < self.per_frame:
            return BadRequest(
                413,
                f"the request's frames decode to more than its budget of {self.per_request} "
                f"pixels ({e})",
            )
        return e


def budgeted(budget: Optional[PixelBudget], decode):
    """`decode(max_pixels)` within the request's budget."""
    if budget is None:
        return decode(thermalloc.DEFAULT_MAX_PIXELS)
    try:
        return budget.take(decode(budget.frame()))
    except BadRequest as e:
        raise budget.refused(e)


def json_frames(body: bytes, budget: Optional[PixelBudget] = None) -> list:
    """The frames of a JSON list: base64 PNG/TIFF strings or raw ``{"data", "width", ...}``."""
    try:
        items = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BadRequest(400, f"the body is not JSON: {e}")
    except RecursionError:
        raise BadRequest(400, "the body's JSON is nested too deeply: expected a list of frames")
    if not isinstance(items, list) or not items:
        raise BadRequest(400, "expected a non-empty JSON list of frames")
    frames = []
    for i, item in enumerate(items):
        raw = item.get("data") if isinstance(item, dict) else item
        if not isinstance(raw, str):
            raise BadRequest(400, f"frames[{i}]: expected a base64 string or an object with data")
        try:
            data = base64.b64decode(raw, validate=True)
        except (binascii.Error, ValueError) as e:
            raise BadRequest(400, f"frames[{i}]: not base64: {e}")
        if isinstance(item, dict):
            w, h, kind = item.get("width"), item.get("height"), item.get("dtype")
            frames.append(budgeted(budget, lambda m: raw_frame(data, w, h, kind, m)))
        else:
            frames.append(budgeted(budget, lambda m: encoded_frame(data, f"frames[{i}]", m)))
    return frames


def multipart_frames(content_type: str, body: bytes, budget: Optional[PixelBudget] = None) -> list:
    """The frames of a multipart body, a PNG or TIFF file a part."""
    head = f"Content-Type: {content_type}\r\nMIME-Version: 1.0\r\n\r\n".encode()
    message = BytesParser(policy=policy.HTTP).parsebytes(head + body)
    if not message.is_multipart():
        raise BadRequest(400, "a multipart body without parts (check the boundary)")
    frames = []
    for i, part in enumerate(message.iter_parts()):
        data = part.get_payload(decode=True) or b""
        name = part.get_filename() or f"part {i}"
        frames.append(budgeted(budget, lambda m: encoded_frame(data, name, m)))
    if not frames:
        raise BadRequest(400, "a multipart body without parts")
    return frames


def authorized(header: Optional[str], token: Optional[str]) -> bool:
    """Whether an ``Authorization`` header gives the token (``Bearer``, in any case, as
    RFC 7235 says of a scheme); anything goes without a token."""
    if token is None:
        return True
    scheme, _, given = (header or "").strip().partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(
        given.strip().encode(), token.encode()
    )


def pose_json(pose, batch: int) -> dict:
    out = {name: float(v) for name, v in zip(POSE_FIELDS, pose, strict=True)}
    out["batch"] = batch
    return out


@serve.deployment
class PoseServer:
    """One engine a replica; concurrent requests batched up to its capacity."""

    def __init__(
        self,
        weights: str,
        engine: dict,
        max_batch: Optional[int],
        batch_wait_s: float,
        token: Optional[str],
        max_body_bytes: int,
        max_pixels: int = thermalloc.DEFAULT_MAX_PIXELS,
        max_request_pixels: Optional[int] = None,
    ):
        import ray

        from thermalloc.ray import adapter_for_gpu

        gpu_ids = ray.get_gpu_ids()
        if gpu_ids and engine.get("adapter") is None:
            engine = {**engine, "adapter_index": adapter_for_gpu(int(gpu_ids[0]), thermalloc.adapters())}
        self.engine = thermalloc.Engine(weights, max_pixels=max_pixels, **engine)
        self.token = token
        self.max_body_bytes = max_body_bytes
        self.max_pixels = max_pixels
        self.max_request_pixels = max_request_pixels or 4 * max_pixels
        # Frames the engine was given and body bytes read: what /healthz tells a caller with the
        # token.
        self.frames_posed = 0
        self.bytes_read = 0
        self.pose_batch.set_max_batch_size(max_batch or self.engine.capacity)
        self.pose_batch.set_batch_wait_timeout_s(batch_wait_s)

    @serve.batch(max_batch_size=8, batch_wait_timeout_s=0.01)
    async def pose_batch(self, frames: list) -> list:
        """Each frame's pose, or the error the engine gave for it (returned, not raised, so
        that it goes to that frame's request alone)."""
        # The engine releases the GIL: the event loop takes requests while it works.
        self.frames_posed += len(frames)
        try:
            poses = await asyncio.to_thread(self.engine.infer, frames)
            return [pose_json(p, len(frames)) for p in poses]
        except REFUSED as e:
            if len(frames) == 1:
                return [e]
        # One frame the engine refuses must not fail the requests batched with it.
        answers = []
        for frame in frames:
            try:
                (pose,) = await asyncio.to_thread(self.engine.infer, [frame])
                answers.append(pose_json(pose, 1))
            except REFUSED as e:
                answers.append(e)
        return answers

    def _authorized(self, request: Request) -> bool:
        return authorized(request.headers.get("authorization"), self.token)

    async def _body(self, request: Request) -> bytes:
        """The body, refused with 413 as soon as it is known to exceed the limit."""
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            raise BadRequest(413, f"a body of {declared} bytes: the limit is {self.max_body_bytes}")
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            self.bytes_read += len(chunk)
            if size > self.max_body_bytes:
                raise BadRequest(413, f"a body over the limit of {self.max_body_bytes} bytes")
            chunks.append(chunk)
        return b"".join(chunks)

    async def _frames(self, route: str, request: Request) -> list:
        body = await self._body(request)
        if not body:
            raise BadRequest(400, "an empty body: expected a frame")
        query = dict(request.query_params)
        content_type = request.headers.get("content-type", "")
        # Parsing and decoding run in a worker thread: a large frame stalls its own request,
        # not the replica's event loop and every request waiting on it.
        return await asyncio.to_thread(self._parse, route, body, query, content_type)

    def _parse(self, route: str, body: bytes, q: dict, content_type: str) -> list:
        budget = PixelBudget(self.max_pixels, self.max_request_pixels)
        if route == "/pose":
            if "width" in q or "height" in q or "dtype" in q:
                w, h, kind = q.get("width"), q.get("height"), q.get("dtype", "uint16")
                return [budgeted(budget, lambda m: raw_frame(body, w, h, kind, m))]
            return [budgeted(budget, lambda m: encoded_frame(body, "the body", m))]
        if content_type.startswith("multipart/"):
            return multipart_frames(content_type, body, budget)
        return json_frames(body, budget)

    async def __call__(self, request: Request):
        route = "/" + request.url.path.strip("/")
        try:
            if route == "/healthz" and request.method == "GET":
                if not self._authorized(request):
                    return JSONResponse({"status": "ok"})
                return JSONResponse(
                    {
                        "status": "ok",
                        "device": self.engine.device,
                        "batch": self.engine.capacity,
                        "frames_posed": self.frames_posed,
                        "bytes_read": self.bytes_read,
                        # The replica's peak resident memory: what a request made it hold.
                        "max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                    }
                )
            if route not in ("/pose", "/poses"):
                raise BadRequest(404, f"no route {route}: POST /pose, POST /poses, GET /healthz")
            if request.method != "POST":
                raise BadRequest(405, f"{request.method} {route}: expected POST")
            if not self._authorized(request):
                raise BadRequest(401, "expected Authorization: Bearer <token>")
            frames = await self._frames(route, request)
        except BadRequest as e:
            return JSONResponse({"error": str(e)}, status_code=e.status)
        poses = await asyncio.gather(*(self.pose_batch(f) for f in frames))
        refused = [p for p in poses if isinstance(p, Exception)]
        if refused:
            return JSONResponse({"error": str(refused[0])}, status_code=400)
        return JSONResponse(poses[0] if route == "/pose" else poses)


def app(
    weights: Union[str, "os.PathLike[str]"],
    *,
    replicas: int = 1,
    max_batch: Optional[int] = None,
    batch_wait_ms: float = 10.0,
    token: Optional[str] = None,
    max_body_bytes: int = DEFAULT_MAX_BODY,
    max_pixels: int = thermalloc.DEFAULT_MAX_PIXELS,
    max_request_pixels: Optional[int] = None,
    backend: str = "gpu",
    adapter: Optional[str] = None,
    precision: str = "f32",
    cpus_per_replica: float = 1.0,
    gpus_per_replica: float = 0,
):
    """The Serve application: ``replicas`` engines, each batching up to ``max_batch`` requests
    (default: its capacity) waiting at most ``batch_wait_ms`` for a batch to fill; a frame may
    decode to ``max_pixels`` pixels, a request's frames to ``max_request_pixels`` together
    (default: four frames' worth)."""
    weights = os.fspath(weights)
    if token is None:
        log.warning(
            "serving without a token: anyone who can reach the port can use the engine "
            "(give token=, or --token-env to the command)"
        )
    if not os.path.isfile(weights):
        raise thermalloc.ThermallocError(f"weights file {weights}: no such file")
    if replicas < 1 or (max_batch is not None and max_batch < 1) or batch_wait_ms < 0:
        raise ValueError("replicas and max_batch must be at least 1, batch_wait_ms at least 0")
    if max_pixels < 1 or (max_request_pixels is not None and max_request_pixels < 1):
        raise ValueError("max_pixels and max_request_pixels must be at least 1")
    engine = {"backend": backend, "adapter": adapter, "precision": precision}
    if max_batch is not None:
        engine["max_batch"] = max_batch
    # Requests queue in the replica, where the batcher sees them, not in the proxy: two
    # batches' worth may wait (Serve's default of 5 would cap every batch at 5).
    batch = max_batch or 8
    return PoseServer.options(
        num_replicas=replicas,
        max_ongoing_requests=2 * batch,
        ray_actor_options={"num_cpus": cpus_per_replica, "num_gpus": gpus_per_replica},
    ).bind(
        weights=os.path.abspath(weights),
        engine=engine,
        max_batch=max_batch,
        batch_wait_s=batch_wait_ms / 1e3,
        token=token,
        max_body_bytes=max_body_bytes,
        max_pixels=max_pixels,
        max_request_pixels=max_request_pixels,
    )


__all__ = [
    "app",
    "authorized",
    "BadRequest",
    "PixelBudget",
    "PoseServer",
    "raw_frame",
    "json_frames",
    "multipart_frames",
]
