"""A synthetic but plausible RGB-D observation, for `sawam predict`, the server's warm-up and examples."""
from __future__ import annotations

import numpy as np


def synthetic_observation(cfg, seed: int = 0, batch: int = 1) -> dict:
    """A table-top scene per camera: a textured floor plane and a box, with matching metric depth
    (and a few sensor holes). Shapes follow :mod:`sawam.batch`."""
    rng = np.random.default_rng(seed)
    h, w = cfg.policy.image_size
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    rgb, depth = {}, {}
    for i, cam in enumerate(cfg.policy.cameras):
        base = 0.4 + 0.3 * i
        d = np.broadcast_to(base + 0.8 * yy, (batch, h, w)).copy()
        img = np.stack([120 + 60 * xx, 110 + 40 * yy, 90 + 30 * xx * yy], 0)
        img = np.broadcast_to(img, (batch, 3, h, w)).copy()
        for b in range(batch):
            y0, x0 = rng.integers(h // 4, h // 2), rng.integers(w // 4, w // 2)
            d[b, y0:y0 + h // 5, x0:x0 + w // 5] -= 0.1
            img[b, :, y0:y0 + h // 5, x0:x0 + w // 5] = np.array([200, 40, 40])[:, None, None]
        d[:, rng.integers(0, h, 5), rng.integers(0, w, 5)] = 0.0  # holes
        rgb[cam] = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
        depth[cam] = d.astype(np.float32)
    obs = {"rgb": rgb, "proprio": rng.uniform(-1, 1, (batch, cfg.policy.proprio_dim)).astype(np.float32),
           "instruction": "lift the red cube"}
    if cfg.policy.with_depth:
        obs["depth"] = depth
    return obs
