"""What the policy server bounds for each client: body, time, memory, work (stdlib only; ``sawam serve`` checks
its flags with it before loading a policy). Field, flag, default: what happens past it.

    max_body_bytes         --max-body-mb            32 MiB   request body (Content-Length or streamed): 413
    max_batch              --max-batch              16       observations per request: 422
    max_num_steps          --max-num-steps          32       denoising steps a request may ask for: 422
    max_instruction_chars  --max-instruction-chars  1000     characters per instruction: 422
    max_sessions           --max-sessions           64       open sessions (ids issued by the server)
    session_ttl_s          --session-ttl            600 s    an idle session expires (next use: 410)
    session_min_idle_s     --session-min-idle       30 s     a full table evicts its least recently used session
                                                             only once it has been idle this long; else 503
    max_pending            --max-pending            64       requests waiting for the model: 503
    max_connections        --max-connections        128      open connections; more are answered 503 and closed
    header_timeout_s       --header-timeout         10 s     request headers complete after the connection opens
                                                             (or after its last response): else 408, closed
    idle_timeout_s         --idle-timeout           5 s      an idle keep-alive connection is closed
    body_timeout_s         --body-timeout           30 s     the whole body arrives after the headers: else 408
    request_timeout_s      --request-timeout        30 s     headers to response (body, queue, model): else 504;
                                                             the model stops at its next denoising step
    text_cache_entries     --text-cache-entries     4096     instruction embeddings kept (LRU) on top of the
    text_cache_bytes       --text-cache-mb          256 MiB  policy's own cached (pinned) instructions
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

MIB = 1 << 20


@dataclass(frozen=True)
class ServerLimits:
    """Every per-client bound of the server (table above); :meth:`validate` names the field and its flag."""

    max_body_bytes: int = 32 * MIB
    max_batch: int = 16
    max_num_steps: int = 32
    max_instruction_chars: int = 1000
    max_sessions: int = 64
    session_ttl_s: float = 600.0
    session_min_idle_s: float = 30.0
    max_pending: int = 64
    max_connections: int = 128
    header_timeout_s: float = 10.0
    idle_timeout_s: float = 5.0
    body_timeout_s: float = 30.0
    request_timeout_s: float = 30.0
    text_cache_entries: int = 4096
    text_cache_bytes: int = 256 * MIB

    def validate(self) -> "ServerLimits":
        """Raise ``ValueError`` naming the first bad field (and its CLI flag); returns ``self``."""
        for f in fields(self):
            v = getattr(self, f.name)
            where = f"{f.name} ({FLAGS[f.name]})"
            if f.type in ("int", int):
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise ValueError(f"{where} must be an integer >= 1, got {v!r}")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{where} must be a finite number of seconds >= 0, got {v!r}")
        for name in ("header_timeout_s", "body_timeout_s", "request_timeout_s", "session_ttl_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} ({FLAGS[name]}) must be > 0 seconds, got {getattr(self, name)!r}")
        return self


FLAGS = {"max_body_bytes": "--max-body-mb", "max_batch": "--max-batch", "max_num_steps": "--max-num-steps",
         "max_instruction_chars": "--max-instruction-chars", "max_sessions": "--max-sessions",
         "session_ttl_s": "--session-ttl", "session_min_idle_s": "--session-min-idle", "max_pending": "--max-pending",
         "max_connections": "--max-connections", "header_timeout_s": "--header-timeout",
         "idle_timeout_s": "--idle-timeout", "body_timeout_s": "--body-timeout",
         "request_timeout_s": "--request-timeout", "text_cache_entries": "--text-cache-entries",
         "text_cache_bytes": "--text-cache-mb"}
MIB_FIELDS = ("max_body_bytes", "text_cache_bytes")  # the flag is in MiB, the field in bytes


def from_flags(values: dict) -> ServerLimits:
    """``ServerLimits`` from flag values (``{field: value}``, MiB for :data:`MIB_FIELDS`); a bad value is a
    ``ValueError`` naming its flag, before anything is converted (``nan`` MiB never reaches ``int()``)."""
    kw = {}
    for name, v in values.items():
        if name in MIB_FIELDS:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{FLAGS[name]} must be a finite number of MiB > 0, got {v!r}")
            v = max(1, int(v * MIB))
        kw[name] = v
    return ServerLimits(**kw).validate()


__all__ = ["FLAGS", "MIB", "MIB_FIELDS", "ServerLimits", "from_flags"]
