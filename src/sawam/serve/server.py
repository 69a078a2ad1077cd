"""The policy server: FastAPI app around one :class:`~sawam.policy.SAWAMPolicy` (wire format: :mod:`.protocol`).

    POST /act       observation -> action chunk (+ future RGB-D) or, in ``mode="step"``, the session's next action
    POST /reset     clear a session's action queue, restart its noise stream (``seed`` or the config's)
    GET  /health    liveness and counters (no token needed)
    GET  /metadata  cameras, image size, depth bounds/units, action/proprio dims and units, chunk length, n_exec

Guarantees: every model call runs on one worker thread, in arrival order, so concurrent clients never
interleave; at most ``max_pending`` requests wait (then 503). Each session (the request's ``session`` or the
``X-Sawam-Session`` header; ``default`` when absent) is an independent copy of the local policy's inference
state: its own action queue and noise stream, so ``step`` requests reproduce ``select_action`` exactly and a
chunk with ``seed`` reproduces ``policy.predict_chunk(obs, seed=seed)`` bit for bit. Sessions idle for
``session_ttl_s`` expire; past ``max_sessions`` the least recently used one is dropped. Bodies over
``max_body_bytes`` get 413, a wrong bearer token 401, undecodable bodies 400, invalid observations 422 (the
message names the field and the expected shape / dtype / unit); all are checked before the model is called.
Waypoint policies (``action_space == "abs_eef_waypoint"``) get :func:`.keystep.postprocess_waypoints` on
every chunk. Bind to loopback unless a token is set and the network is trusted.
"""
from __future__ import annotations

import asyncio
import hmac
import logging
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from fastapi import FastAPI, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from .keystep import (
    WAYPOINT_NAMES,
    WAYPOINT_UNITS,
    is_waypoint_policy,
    postprocess_waypoints,
)
from .protocol import (
    JSON,
    MSGPACK,
    PROTOCOL_VERSION,
    SESSION_HEADER,
    ActRequest,
    PolicyMetadata,
    ProtocolError,
    check_version,
    content_type_of,
    pack,
    request_session,
    unpack,
    validate_observation,
)

log = logging.getLogger("sawam.serve")
DEFAULT_MAX_BODY_BYTES = 32 << 20
DEFAULT_SESSION = "default"


def metadata_for(policy, *, allow_resize: bool = False, max_batch: int = 16, max_body_bytes: int = 0) -> PolicyMetadata:
    cfg, pc = policy.cfg, policy.cfg.policy
    waypoint = is_waypoint_policy(cfg)
    units = ("x,y,z metres (base frame); qx,qy,qz,qw unit quaternion, qw >= 0; gripper 0 open .. 1 closed"
             if waypoint else f"{pc.action_space}, dataset units")
    bounds = {c: tuple(b) for c, b in policy.codec.bounds.items()} if policy.codec is not None else {}
    return PolicyMetadata(
        cameras=tuple(pc.cameras), image_size=tuple(pc.image_size), with_depth=pc.with_depth, depth_bounds_m=bounds,
        action_dim=pc.action_dim, proprio_dim=pc.proprio_dim, action_horizon=pc.action_horizon, n_exec=pc.n_exec,
        action_space=pc.action_space, with_value=pc.with_value, num_steps=cfg.diffusion.num_steps,
        action_names=WAYPOINT_NAMES if waypoint else (), action_units=units,
        proprio_units=", ".join(f"{n} {u}" for n, u in zip(WAYPOINT_NAMES, WAYPOINT_UNITS))
        if waypoint and pc.proprio_dim == len(WAYPOINT_NAMES) else "dataset units", depth_mode=pc.depth_mode, allow_resize=allow_resize, max_batch=max_batch,
        max_body_bytes=max_body_bytes, preset=cfg.name)


@dataclass
class _Session:
    generator: torch.Generator
    last_used: float
    queue: torch.Tensor | None = None
    chunks: int = 0


class PolicyService:
    """Sessions and the single model worker. Methods named ``_in_worker_*`` run on the worker thread only."""

    def __init__(self, policy, meta: PolicyMetadata, *, max_sessions: int = 64, session_ttl_s: float = 600.0,
                 max_pending: int = 64, max_num_steps: int = 64) -> None:
        self.policy, self.meta = policy, meta
        self.waypoint = is_waypoint_policy(policy.cfg)
        self.max_sessions, self.session_ttl_s = max_sessions, session_ttl_s
        self.max_pending, self.max_num_steps = max_pending, max_num_steps
        self.sessions: OrderedDict[str, _Session] = OrderedDict()
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sawam-model")
        self.pending = 0
        self.counts = {"requests": 0, "model_calls": 0, "errors_4xx": 0, "errors_5xx": 0}
        self.started = time.time()

    async def run(self, fn, *args) -> Any:
        if self.pending >= self.max_pending:
            raise ProtocolError(f"server busy: {self.pending} requests are waiting for the model", 503)
        self.pending += 1
        try:
            return await asyncio.get_running_loop().run_in_executor(self.executor, fn, *args)
        finally:
            self.pending -= 1

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)

    # ------------------------------------------------------------------ worker thread
    def _in_worker_session(self, sid: str, now: float) -> _Session:
        for old in [k for k, s in self.sessions.items() if now - s.last_used > self.session_ttl_s and k != sid]:
            del self.sessions[old]
        sess = self.sessions.get(sid)
        if sess is None:
            while len(self.sessions) >= self.max_sessions:
                self.sessions.popitem(last=False)
            sess = _Session(torch.Generator().manual_seed(self.policy.cfg.seed), now)
            self.sessions[sid] = sess
        sess.last_used = now
        self.sessions.move_to_end(sid)
        return sess

    def _in_worker_predict(self, obs: dict, sess: _Session, seed: int | None, **kw) -> dict:
        """``policy.predict_chunk``; without a seed the noise comes from the session's stream, exactly as a local
        policy draws from its own (we lend the session's generator to the policy for the call)."""
        self.counts["model_calls"] += 1
        if seed is not None or not hasattr(self.policy, "_generator"):
            if seed is None:  # a policy without a lendable stream: derive per-call seeds from the session's
                seed = int(torch.randint(0, 2**62, (1,), generator=sess.generator))
            out = self.policy.predict_chunk(obs, seed=seed, **kw)
        else:
            saved, self.policy._generator = self.policy._generator, sess.generator
            try:
                out = self.policy.predict_chunk(obs, seed=None, **kw)
            finally:
                self.policy._generator = saved
        if self.waypoint:
            out = {**out, "actions": postprocess_waypoints(out["actions"])}
        return out

    def _in_worker_act(self, req: ActRequest, obs: dict, submitted: float) -> dict:
        start = time.perf_counter()
        sid = req.session or DEFAULT_SESSION
        sess = self._in_worker_session(sid, time.time())
        try:
            if req.mode == "step":
                b = obs["proprio"].shape[0]
                new = sess.queue is None or sess.queue.shape[1] == 0
                if new:
                    sess.queue = self._in_worker_predict(obs, sess, None)["actions"][:, : self.meta.n_exec]
                    sess.chunks += 1
                elif sess.queue.shape[0] != b:
                    raise ProtocolError(f"session {sid!r} holds a queued chunk for batch {sess.queue.shape[0]}, the "
                                        f"observation has batch {b}: /reset the session first", 422, "obs")
                action, sess.queue = sess.queue[:, 0], sess.queue[:, 1:]
                out = {"action": _np(action), "new_chunk": new, "queued": int(sess.queue.shape[1])}
            else:
                res = self._in_worker_predict(obs, sess, req.seed, return_future=req.return_future,
                                              num_steps=req.num_steps)
                out = _chunk_to_wire(res, req.future_depth_unit)
        except ProtocolError:
            raise
        except (KeyError, ValueError, TypeError) as e:  # the policy's own checks (validation missed something)
            raise ProtocolError(f"the policy rejected the observation: {e}", 422, "obs") from e
        done = time.perf_counter()
        out.update(v=PROTOCOL_VERSION, session=sid, timing={"wait_ms": 1e3 * (start - submitted),
                                                            "model_ms": 1e3 * (done - start)})
        return out

    def _in_worker_reset(self, sid: str, seed: int | None) -> dict:
        sess = self._in_worker_session(sid, time.time())
        sess.queue = None
        sess.generator = torch.Generator().manual_seed(self.policy.cfg.seed if seed is None else int(seed))
        return {"v": PROTOCOL_VERSION, "session": sid, "seed": seed}


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _chunk_to_wire(res: dict, depth_unit: str) -> dict:
    out = {"actions": _np(res["actions"]).astype(np.float32, copy=False)}
    if "value" in res:
        out["value"] = _np(res["value"]).astype(np.float32, copy=False)
    if "future_rgb" in res:
        out["future_rgb"] = {c: _np(v) for c, v in res["future_rgb"].items()}
        out["future_proprio"] = _np(res["future_proprio"]).astype(np.float32, copy=False)
        depth = {c: _np(v).astype(np.float32) for c, v in res.get("future_depth", {}).items()}
        if depth_unit == "mm":
            depth = {c: np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16) for c, d in depth.items()}
        if depth:
            out.update(future_depth=depth, future_depth_unit=depth_unit)
    return out


def _error(e: ProtocolError) -> JSONResponse:
    headers = {"WWW-Authenticate": "Bearer"} if e.status == 401 else None
    return JSONResponse(e.to_wire(), status_code=e.status, headers=headers)


def create_app(policy, *, token: str | None = None, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
               max_sessions: int = 64, session_ttl_s: float = 600.0, max_batch: int = 16, max_pending: int = 64,
               allow_resize: bool = False, max_num_steps: int = 64) -> FastAPI:
    """The FastAPI app serving ``policy`` (``app.state.service`` is its :class:`PolicyService`)."""
    meta = metadata_for(policy, allow_resize=allow_resize, max_batch=max_batch, max_body_bytes=max_body_bytes)
    service = PolicyService(policy, meta, max_sessions=max_sessions, session_ttl_s=session_ttl_s,
                            max_pending=max_pending, max_num_steps=max_num_steps)
    expected = f"Bearer {token}".encode() if token else None

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        service.close()

    app = FastAPI(title="sawam policy server", version=str(PROTOCOL_VERSION), lifespan=lifespan,
                  docs_url=None, redoc_url=None, openapi_url=None)
    app.state.service = service

    def authorize(request: Request) -> None:
        if expected is not None:
            got = request.headers.get("authorization", "").encode()
            if not hmac.compare_digest(got, expected):
                raise ProtocolError("missing or wrong bearer token (header 'Authorization: Bearer <token>')", 401,
                                    "authorization")

    async def read_body(request: Request) -> bytes:
        size = request.headers.get("content-length")
        if size is not None and (not size.isdigit() or int(size) > max_body_bytes):
            raise ProtocolError(f"request body of {size} bytes exceeds the limit of {max_body_bytes} bytes", 413,
                                "body")
        body = bytearray()
        async for part in request.stream():
            body += part
            if len(body) > max_body_bytes:
                raise ProtocolError(f"request body exceeds the limit of {max_body_bytes} bytes", 413, "body")
        return bytes(body)

    async def handle(request: Request, work) -> Response:
        service.counts["requests"] += 1
        try:
            authorize(request)
            ctype = content_type_of(request.headers.get("content-type"))
            body = await read_body(request)
            out = await work(body, ctype, request.headers.get(SESSION_HEADER))
            data = await run_in_threadpool(pack, out, ctype)
            return Response(data, media_type=ctype)
        except ProtocolError as e:
            service.counts["errors_4xx" if e.status < 500 else "errors_5xx"] += 1
            return _error(e)
        except ClientDisconnect:
            log.info("client disconnected before sending its whole request")
            return Response(status_code=400)
        except Exception as e:  # noqa: BLE001 -- one bad request must not stop the server
            log.exception("request failed")
            service.counts["errors_5xx"] += 1
            return _error(ProtocolError(f"internal error: {type(e).__name__}: {e}", 500))

    def decode_act(body: bytes, ctype: str, header: str | None):
        req = ActRequest.from_wire(unpack(body, ctype), header, service.max_num_steps)
        return req, validate_observation(req.obs, meta)

    async def act_work(body: bytes, ctype: str, header: str | None) -> dict:
        req, obs = await run_in_threadpool(decode_act, body, ctype, header)
        return await service.run(service._in_worker_act, req, obs, time.perf_counter())

    async def reset_work(body: bytes, ctype: str, header: str | None) -> dict:
        d = check_version(unpack(body, ctype)) if body else {}
        seed = d.get("seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise ProtocolError(f"seed must be a non-negative int or null, got {seed!r}", 422, "seed")
        sid = request_session(d, header) or DEFAULT_SESSION
        return await service.run(service._in_worker_reset, sid, seed)

    @app.post("/act")
    async def act(request: Request) -> Response:
        return await handle(request, act_work)

    @app.post("/reset")
    async def reset(request: Request) -> Response:
        return await handle(request, reset_work)

    @app.get("/health")
    async def health() -> JSONResponse:
        return JSONResponse({"status": "ok", "protocol_version": PROTOCOL_VERSION, "sessions": len(service.sessions),
                             "pending": service.pending, "uptime_s": time.time() - service.started, **service.counts})

    @app.get("/metadata")
    async def metadata(request: Request) -> Response:
        try:
            authorize(request)
        except ProtocolError as e:
            return _error(e)
        ctype = MSGPACK if "msgpack" in request.headers.get("accept", "") else JSON
        return Response(pack(meta.to_wire(), ctype), media_type=ctype)

    return app


class ServerThread:
    """Run an app under uvicorn in a background thread (tests, benchmarks, notebooks)::

        with ServerThread(create_app(policy)) as srv:
            client = PolicyClient(srv.url)
    """

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0, log_level: str = "warning") -> None:
        import uvicorn

        # uvicorn binds the socket itself: asyncio then sets TCP_NODELAY on every connection (a socket made
        # here with proto 0 would not get it, and Nagle + delayed ACKs add ~40 ms to each response)
        config = uvicorn.Config(app, host=host, port=port, log_level=log_level, access_log=False,
                                timeout_graceful_shutdown=2)
        self.server = uvicorn.Server(config)
        self.host, self.port = host, port
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def __enter__(self) -> "ServerThread":
        self.thread.start()
        deadline = time.time() + 30
        while not self.server.started:
            if time.time() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        self.port = self.server.servers[0].sockets[0].getsockname()[1]
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)


__all__ = ["DEFAULT_MAX_BODY_BYTES", "JSON", "MSGPACK", "PolicyService", "ServerThread", "create_app", "metadata_for"]
