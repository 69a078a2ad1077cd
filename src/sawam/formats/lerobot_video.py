"""RGB storage for LeRobot v3 with PyAV: H.264 mp4 (lossy, tolerance in docs/datasets.md) or PNG bytes (exact).

Encoding: libx264, yuv420p, CRF 18, a key frame every 2 frames (LeRobot's ``g=2``, for cheap random
access) and no B-frames, so every packet has pts == dts = frame index in ``1/fps`` units. Episodes are
encoded one file each and later concatenated by remuxing (no re-encode, no generation loss): frame k of an
episode that starts at ``from_timestamp`` has timestamp ``from_timestamp + k / fps`` in the joined file.
"""
from __future__ import annotations

import io
import os
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from PIL import Image

VIDEO_CODEC = "libx264"
VIDEO_PIX_FMT = "yuv420p"
VIDEO_OPTIONS = {"crf": "18", "g": "2", "bf": "0"}
PNG_COMPRESS_LEVEL = 3
REWIND_S = 2.0  # how much earlier than the wanted frame to seek again when it was not decodable


def encode_video(path: str | os.PathLike, frames: np.ndarray, fps: int) -> None:
    """``frames: T,H,W,3 uint8`` (H and W even) -> an mp4 at ``path`` whose frame k has pts k/fps."""
    t, h, w, c = frames.shape
    if c != 3 or frames.dtype != np.uint8:
        raise ValueError(f"{path}: video frames must be T,H,W,3 uint8, got {frames.shape} {frames.dtype}")
    if h % 2 or w % 2:
        raise ValueError(f"{path}: yuv420p video needs even image sizes, got {h}x{w}; store PNG frames "
                         "(--rgb-storage image; Python: rgb_storage='image')")
    with av.open(str(path), "w", format="mp4") as out:
        stream = out.add_stream(VIDEO_CODEC, rate=int(fps), options=dict(VIDEO_OPTIONS))
        stream.width, stream.height, stream.pix_fmt = w, h, VIDEO_PIX_FMT
        stream.codec_context.time_base = Fraction(1, int(fps))
        for i in range(t):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frames[i]), format="rgb24")
            frame.pts = i
            out.mux(stream.encode(frame))
        out.mux(stream.encode())


def concat_videos(sources: Sequence[str | os.PathLike], dst: str | os.PathLike, fps: int) -> list[float]:
    """Join episode mp4s (same codec settings) into ``dst`` by remuxing; returns each source's start time [s].

    Source i is shifted by the number of frames before it, so timestamps stay exact multiples of 1/fps.
    """
    starts: list[float] = []
    offset_frames = 0
    with av.open(str(dst), "w", format="mp4") as out:
        ostream = None
        for src in sources:
            with av.open(str(src)) as inp:
                istream = inp.streams.video[0]
                if ostream is None:
                    ostream = out.add_stream_from_template(istream)
                    extradata = istream.codec_context.extradata
                elif istream.codec_context.extradata != extradata:
                    raise ValueError(f"{src}: encoded with other codec parameters than {sources[0]}; cannot join")
                shift = round(offset_frames / (fps * istream.time_base))
                n = 0
                for packet in inp.demux(istream):
                    if packet.dts is None:  # demuxer flush packet
                        continue
                    packet.pts += shift
                    packet.dts += shift
                    packet.stream = ostream
                    out.mux(packet)
                    n += 1
            starts.append(offset_frames / fps)
            offset_frames += n
    return starts


def video_info(path: str | os.PathLike) -> dict:
    """The ``info`` block LeRobot stores for a video feature (its ``get_video_info``)."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return {"video.height": s.height, "video.width": s.width, "video.codec": s.codec_context.name,
                "video.pix_fmt": s.pix_fmt, "video.is_depth_map": False, "video.fps": int(s.base_rate),
                "video.channels": 3, "has_audio": len(c.streams.audio) > 0}


def frame_times(path: str | os.PathLike) -> np.ndarray:
    """Presentation time [s] of every frame of the first video stream, from packets (no decoding)."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        pts = [p.pts for p in c.demux(s) if p.pts is not None]
        return np.sort(np.array(pts, dtype=np.float64)) * float(s.time_base)


class VideoFiles:
    """Open mp4 containers (reopened after ``fork``) with seek-and-decode access by timestamp."""

    def __init__(self, max_open: int = 16) -> None:
        self.max_open = max_open
        self._open: dict[str, av.container.InputContainer] = {}
        self._pid = os.getpid()

    def _container(self, path: str):
        if self._pid != os.getpid():  # a DataLoader worker: never share the parent's demuxer state
            self._open, self._pid = {}, os.getpid()
        c = self._open.get(path)
        if c is None:
            if len(self._open) >= self.max_open:
                self._open.pop(next(iter(self._open))).close()
            c = self._open[path] = av.open(path)
            # one decoding thread: no FFmpeg thread pool lingers in a process that DataLoader forks, and
            # workers do not oversubscribe the CPU (frames here are small; seek + 1-2 frames per call)
            c.streams.video[0].codec_context.thread_count = 1
        return c

    def close(self) -> None:
        for c in self._open.values():
            c.close()
        self._open.clear()

    def read(self, path: str | Path, start_s: float, count: int, fps: int, tol_s: float, where: str,
             pix_fmt: str = "rgb24") -> np.ndarray:
        """``count`` frames from ``start_s`` on -> ``count,H,W,3 uint8`` (``pix_fmt="rgb24"``) or ``count,H,W
        uint16`` (``"gray12le"``: LeRobot's 12-bit depth codes); checks each frame's timestamp.

        Seeks to the key frame before ``start_s``; when the wanted frame cannot be decoded from there (open-GOP
        streams such as libx265's defaults, whose leading frames need the previous GOP), seeks
        ``REWIND_S`` earlier, then to the start of the file."""
        path = str(path)
        seeks = sorted({start_s, max(start_s - REWIND_S, 0.0), 0.0}, reverse=True)
        try:
            for k, seek_s in enumerate(seeks):
                out, problem = self._decode(path, seek_s, start_s, count, fps, tol_s, pix_fmt)
                if problem is None or not problem[1] or k == len(seeks) - 1:
                    break
        except av.error.FFmpegError as e:
            self._open.pop(path, None)
            raise ValueError(f"{where}: {path} is not a readable video ({e}); truncated or corrupt file?") from e
        if problem is not None:
            raise ValueError(f"{where}: {problem[0]}")
        if len(out) != count:
            raise ValueError(f"{where}: {path} holds {len(out)} frames from {start_s:.4f}s on, expected {count} "
                             "(truncated video?)")
        return np.stack(out)

    def _decode(self, path: str, seek_s: float, start_s: float, count: int, fps: int, tol_s: float,
                pix_fmt: str) -> tuple[list[np.ndarray], tuple[str, bool] | None]:
        """Frames from ``start_s`` after seeking to ``seek_s``; the problem (and whether the first wanted
        frame was missed, so an earlier seek may find it), or None."""
        c = self._container(path)
        s = c.streams.video[0]
        tb = float(s.time_base)
        c.seek(round(seek_s / tb), stream=s, backward=True, any_frame=False)
        out: list[np.ndarray] = []
        for frame in c.decode(s):
            if frame.pts is None:
                continue
            t = frame.pts * tb
            if t < start_s - tol_s:
                continue
            want = start_s + len(out) / fps
            if abs(t - want) > tol_s:
                return out, (f"frame {len(out)} has timestamp {t:.6f}s, expected {want:.6f}s (+-{tol_s:g}s)",
                             not out and t > want)
            out.append(frame.to_ndarray(format=pix_fmt))
            if len(out) == count:
                break
        return out, None


def png_encode(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return buf.getvalue()


def png_decode(data: bytes, where: str) -> np.ndarray:
    """PNG (or any PIL-readable) bytes -> ``H,W,3 uint8``."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"))
    except Exception as e:  # PIL raises several types for truncated / non-image data
        raise ValueError(f"{where}: image bytes are not a readable image ({e})") from e
