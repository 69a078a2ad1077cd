"""PolicyClient: the local policy's calls over HTTP, so an eval loop does not care where the model runs.

    from sawam.client import PolicyClient

    with PolicyClient("http://gpu-box:8777", token="...") as policy:     # token: or $SAWAM_SERVE_TOKEN
        meta = policy.metadata                                            # cameras, image size, dims, n_exec
        units = policy.server_metadata().depth_bounds_m                   # + depth bounds, units, limits
        policy.reset(seed=0)
        while not done:
            action = policy.select_action(obs)                            # B,D numpy; a chunk every n_exec
        chunk = policy.predict_chunk(obs, seed=0, return_future=True)     # {"actions": B,H,D, ...}

Observations follow :mod:`sawam.batch` (numpy arrays; torch tensors are converted). Depth is sent with its
unit: ``obs["depth_unit"]`` when given, else ``"mm"`` for uint16 maps and ``"m"`` for float ones (real RGB-D
cameras such as RealSense and Orbbec give uint16 millimetres: pass them as they are). Results are numpy:
``future_depth`` is float32 metres whatever unit it travelled in. Each client is one server session (its
own action queue and noise stream): the server issues its id (``POST /session``) on the client's first call
that needs one (``reset``, ``select_action``, ``predict_chunk`` without ``seed``); ``session=`` resumes an
id a server issued before. ``close()`` closes the session it opened. A session the server expired or evicted
makes the next ``select_action`` / ``predict_chunk`` raise :class:`PolicyServerError` (status 410, the
message says why); ``reset`` then opens a new session, since a reset discards the old state anyway. It
implements :class:`sawam.protocols.Policy`; the noise is drawn on the server, so ``predict_chunk`` seeds
through ``seed`` (or the session's stream, see :meth:`reset`) and refuses a local ``generator``.

This module needs numpy, msgpack and httpx only -- never torch -- so it runs in a simulator's environment with
other pins (``import sawam`` and :mod:`sawam.protocols` load no torch either): install sawam there without its
dependencies and add the ``client`` extra's packages (``pip install --no-deps sawam`` then ``pip install numpy
msgpack httpx``; scripts/libero/setup_env.sh does it). Server-side refusals raise :class:`PolicyServerError` with
the HTTP status and the server's message.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import httpx
import numpy as np

from ..protocols import PolicyMetadata
from .protocol import (
    JSON,
    MSGPACK,
    PROTOCOL_VERSION,
    SESSION_HEADER,
    ServerMetadata,
    pack,
    unpack,
)

DEFAULT_URL = "http://127.0.0.1:8777"


class PolicyServerError(RuntimeError):
    """The server refused or failed a request: ``status`` (HTTP), ``message`` and the offending ``field``."""

    def __init__(self, status: int, message: str, field: str | None = None) -> None:
        super().__init__(f"policy server answered {status}: {message}")
        self.status, self.message, self.field = status, message, field


def _numpy(x: Any) -> Any:
    if hasattr(x, "detach") and hasattr(x, "numpy"):  # a torch tensor, without importing torch
        return x.detach().cpu().numpy()
    return x


def encode_observation(obs: Mapping[str, Any]) -> dict:
    """A local observation -> the wire's: arrays as numpy, proprio as float32, depth with its declared unit."""
    out: dict[str, Any] = {}
    for key, value in obs.items():
        if isinstance(value, Mapping):
            out[key] = {str(c): _numpy(v) for c, v in value.items()}
        elif key == "proprio":
            v = np.asarray(_numpy(value))
            out[key] = v.astype(np.float32) if v.dtype == np.float64 else v
        else:
            out[key] = _numpy(value)
    if isinstance(out.get("instruction"), tuple):
        out["instruction"] = list(out["instruction"])
    depth = out.get("depth")
    if isinstance(depth, dict) and "depth_unit" not in out:
        kinds = {("mm" if np.asarray(d).dtype == np.uint16 else "m") for d in depth.values()}
        if len(kinds) > 1:
            raise ValueError("depth maps mix uint16 (millimetres) and float (metres); convert them to one unit "
                             "or set obs['depth_unit']")
        out["depth_unit"] = kinds.pop() if kinds else "m"
    return out


class PolicyClient:
    """Same ``predict_chunk`` / ``select_action`` / ``reset`` / ``metadata`` as :class:`sawam.SAWAMPolicy`
    (:class:`sawam.protocols.Policy`), against a server.

    ``http_client``: an ``httpx.Client`` to use instead of opening one (e.g. fastapi's ``TestClient``);
    ``wire``: ``"msgpack"`` (default) or ``"json"``.
    """

    needs_observation = True

    def __init__(self, url: str = DEFAULT_URL, *, token: str | None = None, session: str | None = None,
                 timeout: float = 60.0, wire: str = "msgpack", http_client: httpx.Client | None = None) -> None:
        if wire not in ("msgpack", "json"):
            raise ValueError(f"wire must be 'msgpack' or 'json', got {wire!r}")
        self.ctype = MSGPACK if wire == "msgpack" else JSON
        self.session: str | None = session
        self._opened = False  # this client opened self.session (and closes it)
        token = token if token is not None else os.environ.get("SAWAM_SERVE_TOKEN")
        headers = {"Content-Type": self.ctype, "Accept": self.ctype}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self._own = http_client is None
        self.http = http_client or httpx.Client(base_url=url.rstrip("/"), timeout=timeout)
        self.headers = headers
        self._meta: ServerMetadata | None = None

    # ------------------------------------------------------------------ plumbing
    def _check(self, r: httpx.Response) -> httpx.Response:
        if r.status_code >= 400:
            try:
                err = r.json()["error"]
                raise PolicyServerError(r.status_code, err.get("message", ""), err.get("field"))
            except (ValueError, KeyError, TypeError):
                raise PolicyServerError(r.status_code, r.text[:500]) from None
        return r

    def _post(self, path: str, payload: dict, session: str | None = None) -> dict:
        headers = self.headers if session is None else {**self.headers, SESSION_HEADER: session}
        r = self._check(self.http.post(path, content=pack(payload, self.ctype), headers=headers))
        return unpack(r.content, self.ctype)

    def _open(self, seed: int | None = None) -> str:
        """A new server-issued session (its noise stream seeded with ``seed`` or the config's)."""
        self.session = self._post("/session", {"v": PROTOCOL_VERSION, "seed": seed})["session"]
        self._opened = True
        return self.session

    def _session(self) -> str:
        return self.session if self.session is not None else self._open()

    def close(self) -> None:
        """Close the session this client opened (best effort) and the HTTP client it opened."""
        if self._opened and self.session is not None:
            try:
                self._check(self.http.delete("/session", headers={**self.headers, SESSION_HEADER: self.session}))
            except (httpx.HTTPError, PolicyServerError):
                pass  # expired, evicted or unreachable: nothing left to free
            self.session, self._opened = None, False
        if self._own:
            self.http.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ the policy's calls
    def health(self) -> dict:
        return self._check(self.http.get("/health")).json()

    @property
    def metadata(self) -> PolicyMetadata:
        """The served policy's :class:`~sawam.protocols.PolicyMetadata` (asked once, then cached)."""
        return self.server_metadata().policy

    def server_metadata(self, refresh: bool = False) -> ServerMetadata:
        """``GET /metadata``: the policy's fields plus the server's depth bounds, units and limits (cached;
        ``refresh`` asks again)."""
        if self._meta is None or refresh:
            headers = {k: v for k, v in self.headers.items() if k != "Content-Type"}
            r = self._check(self.http.get("/metadata", headers={**headers, "Accept": JSON}))
            meta = r.json()
            if meta.get("protocol_version") != PROTOCOL_VERSION:
                raise PolicyServerError(r.status_code, f"server speaks protocol {meta.get('protocol_version')}, "
                                                       f"this client {PROTOCOL_VERSION}")
            self._meta = ServerMetadata.from_wire(meta)
        return self._meta

    def predict_chunk(self, obs: Mapping[str, Any], *, return_future: bool = False, seed: int | None = None,
                      generator: Any = None, num_steps: int | None = None,
                      future_depth_unit: str = "m") -> dict[str, Any]:
        """``actions: B,H,D`` float32 (and ``value``; with ``return_future`` ``future_rgb``, ``future_depth``
        in float32 metres, ``future_proprio``). Same observation and ``seed``: the local policy's chunk, bit
        for bit. Without ``seed`` the noise comes from this client's session stream (see :meth:`reset`).
        ``generator``: refused (``ValueError``): the server draws the noise, a local generator cannot reach it."""
        if generator is not None:
            raise ValueError("PolicyClient.predict_chunk: a generator cannot travel to the server (the noise is drawn "
                             "there); pass seed=, or reset(seed) this client's session stream")
        out = self._post("/act", {"v": PROTOCOL_VERSION, "mode": "chunk", "obs": encode_observation(obs),
                                  "seed": seed, "return_future": return_future, "num_steps": num_steps,
                                  "future_depth_unit": future_depth_unit},
                         session=self._session() if seed is None else self.session)
        if out.pop("future_depth_unit", "m") == "mm":
            out["future_depth"] = {c: d.astype(np.float32) * np.float32(0.001) for c, d in out["future_depth"].items()}
        self.last_timing = out.pop("timing", None)
        for k in ("v", "session"):
            out.pop(k, None)
        return out

    def select_action(self, obs: Mapping[str, Any]) -> np.ndarray:
        """``B,D``: the next action of this session; the server predicts a new chunk every ``n_exec`` calls."""
        out = self._post("/act", {"v": PROTOCOL_VERSION, "mode": "step", "obs": encode_observation(obs)},
                         session=self._session())
        self.last_timing = out.get("timing")
        return out["action"]

    def reset(self, seed: int | None = None) -> None:
        """Clear this session's action queue; restart its noise stream (``seed`` or the policy config's).
        Without a session, or when the server expired / evicted it (404 / 410), a new session is opened."""
        if self.session is None:
            self._open(seed)
            return
        try:
            self._post("/reset", {"v": PROTOCOL_VERSION, "seed": seed}, session=self.session)
        except PolicyServerError as e:
            if e.status not in (404, 410):
                raise
            self._open(seed)


__all__ = ["DEFAULT_URL", "PolicyClient", "PolicyServerError", "encode_observation"]
