"""Failure records and the online early-failure monitor inside closed-loop rollouts (paper Fig. 5).

One :class:`FailureProbe` per :class:`~sawam.sim.evaluate.EpisodeRunner`; the runner calls, per step ``t``:
``due(t)`` (is a comparison frame needed at ``t``: then it renders with segmentation),
``on_chunk(t, out)`` when a chunk is predicted, ``on_action(t, action)`` with the action executed,
``on_frame(t, frame)`` with a clean (no sensor noise) frame observed with ``masks=True``, and
``finish(success)`` at the end, which writes the record and returns the rollout's fields.

Grasp attempt: the first step ``t_g`` whose executed gripper command closes, ``action[-1] > 0``, after
being open (``<= 0``; the gripper starts open, so a closing command at step 0 counts).

Evaluated chunk: the first chunk predicted at a step ``t_c >= t_g`` (the chunk predicted at ``t_g`` itself
when one is; until it is chosen every chunk is predicted with ``return_future=True``, and every chunk with
the monitor on; asking for the future changes no action). Its predicted depth of ``camera`` depicts step ``t_c + H`` (``H``: the
policy's ``action_horizon``); the depth and the target-object mask rendered at that step are put into
the policy's view (:func:`sawam.data.augment.policy_view`: the 90 % centre crop when the policy
crops, else the resize), ``K`` with :func:`~sawam.sim.failure.view_intrinsics`. Policies without a
predicted future depth (experts, random, RGB-only) get the *static* predictor: the depth observed at
``t_g`` stands for the prediction of step ``t_g + H`` (``meta["predictor"] == "static"``).

When the episode ends (success or budget) before the due step, the rollout keeps running for the record
only; the outcome, length and final state stay those of the episode. A rollout without a grasp attempt
gets a ``.json`` record with ``object_error: null`` (``event: "no_grasp"``), which ``sawam failure``
counts as dropped. The comparison frames are rendered without sensor noise / holes (pose and lighting
perturbations do apply: they are the camera the policy saw).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from ..batch import to_numpy
from ..data.augment import policy_view
from ..protocols import Policy
from .env import target_mask
from .failure import FailureMonitor, object_error, view_intrinsics
from .records import FORMAT, write_record

DEFAULT_HORIZON = 8  # due offset for the static predictor when the policy declares no action_horizon


def policy_view_info(policy: Policy) -> dict[str, Any]:
    """``image_size``, ``crop`` and ``action_horizon`` of the view the policy predicts in, from its
    :class:`~sawam.protocols.PolicyMetadata` (``image_size``, ``test_time_crop``, ``action_horizon``); all
    unknown (None, no crop) for a policy that observes nothing (experts, random). A policy that does not
    declare ``test_time_crop`` (a policy server of an older sawam) is assumed to crop, the training default
    (``train.augment = True``): ``crop_assumed``."""
    m = policy.metadata
    if not policy.needs_observation or m.image_size is None:
        return {"image_size": None, "crop": False, "action_horizon": None, "crop_assumed": False}
    assumed = m.test_time_crop is None
    return {"image_size": m.image_size, "crop": True if assumed else m.test_time_crop,
            "action_horizon": m.action_horizon, "crop_assumed": assumed}


class FailureProbe:
    """Grasp detection, the failure record and the online monitor of one runner (see the module docstring)."""

    def __init__(self, cfg, env, policy: Policy, info: dict[str, Any]) -> None:
        self.cfg, self.env = cfg, env
        self.camera = cfg.failure_camera
        if self.camera not in env.cameras:
            raise ValueError(f"failure camera {self.camera!r} is not rendered (cameras: {list(env.cameras)})")
        self.records = Path(cfg.failure_records) if cfg.failure_records else None
        self.view = policy_view_info(policy)
        self.size = tuple(self.view["image_size"] or env.image_size)
        self.policy_h = self.view["action_horizon"]
        if cfg.failure_horizon is not None and int(cfg.failure_horizon) < 1:
            raise ValueError(f"failure_horizon must be >= 1, got {cfg.failure_horizon}")
        self.K = view_intrinsics(env.intrinsics()[self.camera], env.image_size, self.size,
                                 0.9 if self.view["crop"] else None)
        self.chunked = policy.needs_observation  # the runner asks an observing policy for chunks
        self.policy_name = info.get("spec", "")
        self.monitor = None
        if cfg.monitor is not None:
            if not self.chunked:
                raise ValueError("monitor needs a chunked policy that predicts future depth (predict_chunk)")
            self.monitor = FailureMonitor(float(cfg.monitor), camera=self.camera, K=self.K)

    @property
    def wants_future(self) -> bool:
        """Ask this chunk for its predicted future: the monitor checks every chunk; a record needs the chunk at or
        after the grasp, and any chunk before it may turn out to start with the grasp."""
        return self.monitor is not None or (self.records is not None and self.pending is None and self.result is None)

    def horizon(self, chunk_len: int | None = None, world_model: bool = False) -> int:
        h = self.cfg.failure_horizon
        if world_model and h is not None and self.policy_h is not None and int(h) != self.policy_h:
            raise ValueError(f"failure_horizon={h} but the policy predicts the frame {self.policy_h} steps ahead "
                             "(leave failure_horizon unset for a world-model policy)")
        return int(h or self.policy_h or chunk_len or DEFAULT_HORIZON)

    # ------------------------------------------------------------------ per rollout
    def reset(self, seed: int, index: int, episode_seed: int) -> None:
        self.seed, self.index, self.episode_seed = int(seed), int(index), int(episode_seed)
        self.grasp_step, self.ended = None, False
        self.chunk: tuple[int, dict] | None = None  # last chunk: (step, output)
        self.pending: dict[str, Any] | None = None  # the record's prediction, waiting for its due step
        self.result: dict[str, Any] | None = None
        self.monitor_due: set[int] = set()
        if self.monitor is not None:
            self.monitor.reset()

    @property
    def record_pending(self) -> bool:
        """The record still needs steps (a grasp was attempted and its comparison frame is not rendered yet)."""
        return self.records is not None and self.grasp_step is not None and self.result is None

    def due(self, t: int) -> bool:
        return (self.pending is not None and self.pending["due"] == t) or (not self.ended and t in self.monitor_due)

    def _future_depth(self, out) -> np.ndarray | None:
        fd = out.get("future_depth") if isinstance(out, dict) else None
        if not fd or self.camera not in fd:
            return None
        d = to_numpy(fd[self.camera])[0].astype(np.float32)
        if tuple(d.shape) != self.size:
            raise ValueError(f"the predicted depth of {self.camera!r} is {d.shape}, not the policy's view {self.size} "
                             "(cfg.policy.image_size)")
        return d

    def on_chunk(self, t: int, out: dict) -> None:
        self.chunk = (t, out)
        pred = self._future_depth(out)
        n = len(to_numpy(out["actions"])[0])
        if self.monitor is not None and not self.ended:
            if pred is None:
                raise ValueError(f"monitor: the policy's chunk has no future_depth[{self.camera!r}]")
            due = t + self.horizon(n, world_model=True)
            self.monitor.expect(due, pred)
            self.monitor_due.add(due)
        if self.records is not None and self.grasp_step is not None and self.pending is None and self.result is None:
            self._select(t, out)

    def _select(self, t: int, out: dict) -> None:
        pred = self._future_depth(out)
        if pred is None:  # a chunked policy without future depth: static predictor from the frame at t_g
            return
        rgb = (out.get("future_rgb") or {}).get(self.camera)
        if rgb is not None:
            rgb = to_numpy(rgb)[0]
            rgb = np.transpose(rgb, (1, 2, 0)) if rgb.shape[0] == 3 and rgb.shape[-1] != 3 else rgb
        h = self.horizon(len(to_numpy(out["actions"])[0]), world_model=True)
        self.pending = {"due": t + h, "start": t, "horizon": h, "pred": pred, "pred_rgb": rgb,
                        "predictor": "world_model"}

    def on_action(self, t: int, action) -> bool:
        """Grasp detection on the executed action; True when the static predictor needs the frame at ``t``.
        Before the first closing command every command was open, so the first ``action[-1] > 0`` is the attempt."""
        if self.ended or self.grasp_step is not None or not float(np.asarray(action).reshape(-1)[-1]) > 0:
            return False
        self.grasp_step = t
        if self.records is None:
            return False
        if self.chunk is not None and self.chunk[0] == t:
            self._select(t, self.chunk[1])
        if self.pending is None and (not self.chunked or self.chunk is None
                                     or self._future_depth(self.chunk[1]) is None):
            self.pending = {"due": None, "start": t, "horizon": self.horizon(), "pred": None, "pred_rgb": None,
                            "predictor": "static"}
            return True
        return False

    def _in_view(self, frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Clean depth, target mask and RGB of the probe camera in the policy's view."""
        d = frame.depth[self.camera]
        m = target_mask(frame.masks[self.camera])
        rgb = frame.rgb[self.camera]
        if tuple(d.shape) == self.size and not self.view["crop"]:
            return d, m, rgb
        cfg = SimpleNamespace(policy=SimpleNamespace(image_size=self.size))
        r, dv, mv = policy_view(cfg, torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))[None],
                                torch.from_numpy(d)[None], torch.from_numpy(m)[None], self.view["crop"])
        return dv[0].numpy(), mv[0].numpy(), r[0].permute(1, 2, 0).numpy()

    def on_frame(self, t: int, frame) -> None:
        """A frame observed with ``masks=True`` at step ``t`` (before the step's action is applied)."""
        depth, mask, rgb = self._in_view(frame)
        if self.monitor is not None and not self.ended and t in self.monitor_due:
            self.monitor_due.discard(t)
            self.monitor.observe(t, depth, mask)
        p = self.pending
        if p is None:
            return
        if p["predictor"] == "static" and p["due"] is None:  # the observation at t_g is the prediction
            p.update(due=t + p["horizon"], pred=depth.astype(np.float32), pred_rgb=rgb)
        elif p["due"] == t:
            self.pending = None
            self.result = {"steps": [p["start"], t], "horizon": p["horizon"], "predictor": p["predictor"],
                           "pred": p["pred"], "pred_rgb": p["pred_rgb"], "real": depth.astype(np.float32),
                           "mask": mask, "real_rgb": rgb, "cam_to_world": frame.extrinsics[self.camera],
                           "after_end": self.ended}

    def finish(self, success: bool, length: int) -> dict[str, Any]:
        """Write the rollout's record (with ``failure_records``) and return its fields for the eval report."""
        out: dict[str, Any] = {}
        if self.monitor is not None:
            hist = self.monitor.history
            errs = [h["error"] for h in hist if math.isfinite(h["error"])]
            first = next((h["step"] for h in hist if h["flag"]), None)
            out["monitor"] = {"flagged": bool(self.monitor.flagged), "first_flag_step": first,
                              "comparisons": len(hist), "max_error": max(errs) if errs else None}
        if self.records is None:
            return out
        name = f"{self.cfg.task}_seed{self.seed}_ep{self.index:03d}"
        meta = {"camera": self.camera, "task": self.cfg.task, "seed": self.seed, "episode": self.index,
                "episode_seed": self.episode_seed, "policy": self.policy_name, "grasp_step": self.grasp_step,
                "length": int(length), "view": {"image_size": list(self.size), "crop": self.view["crop"]}}
        r = self.result
        if r is None:
            meta.update(event="no_grasp" if self.grasp_step is None else "no_comparison_frame")
            path = self.records / f"{name}.json"
            self.records.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"format": FORMAT, "success": bool(success), "object_error": None, **meta},
                                       indent=1) + "\n")
            out.update(failure_record=str(path), grasp_step=self.grasp_step, object_error=None)
            return out
        err = object_error(r["pred"], r["real"], r["mask"], self.K)
        meta.update(event="grasp", steps=r["steps"], horizon=r["horizon"], predictor=r["predictor"],
                    due_after_end=r["after_end"], mask_pixels=int(r["mask"].sum()))
        extra = {"cam_to_world": r["cam_to_world"], "real_rgb": r["real_rgb"]}
        if r["pred_rgb"] is not None and np.shape(r["pred_rgb"]) == np.shape(r["real_rgb"]):
            extra["pred_rgb"] = np.asarray(r["pred_rgb"], np.uint8)
        path = write_record(self.records / f"{name}.npz", r["pred"], r["real"], r["mask"], self.K, bool(success),
                            **extra, **meta)
        out.update(failure_record=str(path), grasp_step=self.grasp_step,
                   object_error=None if not math.isfinite(err) else float(err))
        return out


def probe_summary(records: list[dict], cfg) -> dict[str, Any]:
    """``monitor``: flagged rollouts and the success rate with / without a flag; ``failure_records``: counts."""
    out: dict[str, Any] = {}
    if cfg.monitor is not None:
        flagged = [r for r in records if r["monitor"]["flagged"]]
        clean = [r for r in records if not r["monitor"]["flagged"]]

        def rate(rs):
            return sum(r["success"] for r in rs) / len(rs) if rs else None

        out["monitor"] = {"threshold": float(cfg.monitor), "camera": cfg.failure_camera, "rollouts": len(records),
                          "flagged": len(flagged), "flagged_successes": sum(r["success"] for r in flagged),
                          "flagged_success_rate": rate(flagged), "unflagged_success_rate": rate(clean),
                          "comparisons": sum(r["monitor"]["comparisons"] for r in records)}
    if cfg.failure_records:
        with_error = [r for r in records if r.get("object_error") is not None]
        out["failure_records"] = {"dir": str(cfg.failure_records), "camera": cfg.failure_camera,
                                  "written": sum(bool(r.get("failure_record")) for r in records),
                                  "with_error": len(with_error),
                                  "no_grasp": sum(r.get("grasp_step") is None for r in records)}
    return out
