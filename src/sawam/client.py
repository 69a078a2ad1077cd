"""``from sawam.client import PolicyClient``: the remote policy client (numpy + httpx + msgpack; see :mod:`sawam.serve.client`)."""
from .serve.client import PolicyClient, PolicyServerError, encode_observation

__all__ = ["PolicyClient", "PolicyServerError", "encode_observation"]
