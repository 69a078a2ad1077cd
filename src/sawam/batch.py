"""Named keys of observations and training batches, and their shape contracts.

Observation (``SAWAMPolicy.predict_chunk``; checked once, where it enters, by
:class:`sawam.observation.Observation`, which holds it typed and reads as this mapping too):
    RGB          {camera: B,3,H,W uint8}  (B,H,W,3 is accepted; an ``Observation`` holds B,H,W,3 views)
    DEPTH        {camera: B,H,W float metres}; 0 / NaN / inf are holes (only with depth)
    PROPRIO      B,P float, dataset units
    INSTRUCTION  list of B strings (or one string for the whole batch)

Training batch adds:
    FUTURE_RGB, FUTURE_DEPTH, FUTURE_PROPRIO   the observation at t + H, same contracts
    ACTIONS      B,H,D float, dataset units: a_t .. a_{t+H-1}
    ACTION_IS_PAD  B,H bool: True on steps padded past the episode end (no loss)
    VALUE        B float in [-1,1]: rescaled Monte-Carlo return at t + H
    LATENTS      optional, B,C,T,h,w: the tokenizer latents of the whole slot sequence, exactly what
                 ``SAWAMPolicy.encode_latents`` returns (vector slots hold placeholders). When present the
                 batch needs no RGB/depth: training reads a latent cache instead of pixels.
"""
import numpy as np

RGB = "rgb"
DEPTH = "depth"
PROPRIO = "proprio"
INSTRUCTION = "instruction"
FUTURE_RGB = "future_rgb"
FUTURE_DEPTH = "future_depth"
FUTURE_PROPRIO = "future_proprio"
ACTIONS = "actions"
ACTION_IS_PAD = "action_is_pad"
VALUE = "value"
LATENTS = "latents"

OBSERVATION_KEYS = (RGB, DEPTH, PROPRIO, INSTRUCTION)
TRAINING_KEYS = OBSERVATION_KEYS + (FUTURE_RGB, FUTURE_DEPTH, FUTURE_PROPRIO, ACTIONS, ACTION_IS_PAD, VALUE)


def to_numpy(x) -> np.ndarray:
    """A policy output (torch tensor on any device, or array-like) as a numpy array, without importing torch."""
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def _batch_of(obs) -> int:
    proprio = obs.get(PROPRIO)
    if proprio is None:
        raise KeyError(f"observation has no {PROPRIO!r} (expected B,P)")
    return int(np.shape(proprio)[0])


def concat_observations(observations: list) -> dict:
    """One observation batch from several (each in the contract above, numpy arrays): images and proprio
    concatenated along the batch axis in order, instructions expanded to one string per sample.
    Every observation must have the same cameras."""
    if not observations:
        raise ValueError("concat_observations: no observations")
    first = observations[0]
    out: dict = {}
    for key in (RGB, DEPTH):
        if key not in first:
            continue
        cams = list(first[key])
        for i, o in enumerate(observations):
            if list(o.get(key, {})) != cams:
                raise ValueError(f"observation {i}: {key!r} cameras {list(o.get(key, {}))} differ from the first's {cams}")
        out[key] = {c: np.concatenate([np.asarray(o[key][c]) for o in observations]) for c in cams}
    out[PROPRIO] = np.concatenate([np.asarray(o[PROPRIO]) for o in observations])
    texts: list = []
    for o in observations:
        text, n = o.get(INSTRUCTION), _batch_of(o)
        texts += [text] * n if isinstance(text, str) else list(text)
    out[INSTRUCTION] = texts
    return out


def take_sample(tree, k: int):
    """Sample ``k`` of a batched output (nested dicts of ``B,...`` arrays or tensors), as a batch of one."""
    if isinstance(tree, dict):
        return {key: take_sample(v, k) for key, v in tree.items()}
    return tree[k: k + 1]
