"""Adapters over the heavy pretrained parts (Wan VAE, Cosmos DiT, text encoders); imported lazily."""
