"""``torchvision.io.VideoReader`` (pyav backend semantics) on PyAV: keyframe seek, then frames in order."""
from __future__ import annotations

import av
import torch


class VideoReader:
    def __init__(self, path: str, stream: str = "video") -> None:
        if stream != "video":
            raise ValueError(f"only the video stream is supported, got {stream!r}")
        self.container = av.open(str(path))
        self._stream = self.container.streams.video[0]
        self._frames = self.container.decode(self._stream)

    def seek(self, time_s: float, keyframes_only: bool = False) -> VideoReader:
        tb = self._stream.time_base
        self.container.seek(int(time_s / tb), stream=self._stream, backward=True, any_frame=not keyframes_only)
        self._frames = self.container.decode(self._stream)
        return self

    def __iter__(self) -> VideoReader:
        return self

    def __next__(self) -> dict:
        frame = next(self._frames)
        data = torch.from_numpy(frame.to_ndarray(format="rgb24")).permute(2, 0, 1).contiguous()
        return {"data": data, "pts": float(frame.pts * self._stream.time_base)}
