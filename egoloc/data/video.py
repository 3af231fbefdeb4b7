"""A video file as a clip: frames sampled at the clip rate (5 fps) into a frame folder.

Sampling rule: times are seconds from the video's first decoded frame. Clip frame ``k`` (0-based,
contiguous) is the first decoded frame whose time reaches the next target time ``j / fps`` to
within half a source frame; after it the next target is the first ``j / fps`` beyond that
frame's time. A constant-rate source (30 fps) thus gives every 6th frame and times ``k / 5``; a
variable-rate source keeps each frame's true time in :attr:`DecodedVideo.times`, so a time the
user gives (``--at 12.5``) maps to the frame that was really shown then.

Frames are stored as JPEG files ``<out_dir>/<clip_uid>/<frame:06d>.jpg`` (the layout of
:data:`egoloc.data.frames.DEFAULT_PATTERN`, so a :class:`~egoloc.data.frames.FrameSource`
reads them), upright (a phone video's display rotation applied) and, with ``max_side``, shrunk
so that their longer side is at most that many pixels. ``<out_dir>/video.json`` is written last
and records the times, sizes and the settings hash (video path, size and modification time,
fps, ``max_side``): decoding is skipped when it exists with the same hash, and a decode with
other settings first removes the old frames.

PyAV decodes when it is installed; OpenCV's ``VideoCapture`` is the fallback (also tried when
PyAV cannot open the file). A file neither can read is an :class:`~egoloc.errors.InputError`.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm.auto import tqdm

from egoloc.data.frames import DEFAULT_PATTERN, FrameSource
from egoloc.errors import InputError
from egoloc.utils.io import atomic_path, read_json, settings_hash, write_json

log = logging.getLogger("egoloc.data.video")

INDEX_NAME = "video.json"
FORMAT = "egoloc-video-frames"
CLIP_FPS = 5.0
"""The clip rate of Ego4D clips, and the default sampling rate."""

JPEG_QUALITY = 95
BACKENDS = ("auto", "pyav", "opencv")
_EXPECTED = "a video file that PyAV or OpenCV can decode (mp4, mov, mkv, avi, webm, ...)"


@dataclass(frozen=True)
class DecodedVideo:
    """A video decoded into a clip's frame folder.

    Attributes:
        video: the source video file.
        frames: where the frames are (read them with ``clip_uid``).
        clip_uid: the clip name of the frames' folder.
        times: ``(F,)`` float64 seconds from the video's first frame of clip frames ``0..F-1``.
        fps: the clip rate the video was sampled at.
        source_fps: the video's own average frame rate (``None`` when it does not say).
        width, height: size of the stored frames (upright, after ``max_side``).
        rotation: display rotation applied to the decoded pictures, degrees counter-clockwise.
        brightness: ``(F,)`` mean grey level (0-255) of each stored frame.
        decoder: ``"pyav"`` or ``"opencv"``.
        skipped: decoded pictures that could not be converted (damaged stream), counted.
    """

    video: Path
    frames: FrameSource
    clip_uid: str
    times: np.ndarray
    fps: float
    source_fps: float | None
    width: int
    height: int
    rotation: int
    brightness: np.ndarray
    decoder: str
    skipped: int = 0

    @property
    def num_frames(self) -> int:
        """Number of clip frames."""
        return int(self.times.size)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last clip frame."""
        return float(self.times[-1] - self.times[0]) if self.times.size else 0.0

    def frame_paths(self) -> list[tuple[int, Path]]:
        """``(frame number, path)`` of every clip frame, in order."""
        return [(k, self.frames.path(self.clip_uid, k)) for k in range(self.num_frames)]

    def read(self, frame_number: int) -> np.ndarray:
        """One frame, RGB uint8 ``(H, W, 3)``."""
        return self.frames.read(self.clip_uid, frame_number)

    def time_of(self, frame_number: int) -> float:
        """The time (seconds) of a clip frame."""
        if not 0 <= frame_number < self.num_frames:
            raise InputError(
                "--at-frame",
                None,
                f"a clip frame from 0 to {self.num_frames - 1} (the video has {self.num_frames}"
                f" frames at {self.fps:g} fps)",
                frame_number,
            )
        return float(self.times[frame_number])

    def frame_at(self, seconds: float) -> int:
        """The clip frame shown at a time: the last one whose time is at or before it.

        Raises:
            InputError: a time before the first frame or after the end of the video.
        """
        if not self.times.size or not math.isfinite(seconds) or seconds < self.times[0]:
            raise InputError("--at", None, "a time within the video, in seconds", seconds)
        if seconds > self.times[-1] + 1.0 / self.fps:
            raise InputError(
                "--at", None, f"a time up to {self.times[-1]:.2f} s (the end of the video)", seconds
            )
        return int(np.searchsorted(self.times, seconds, side="right") - 1)

    def to_json(self, key: str) -> dict[str, Any]:
        """The index file's content (``key``: the settings hash)."""
        return {
            "format": FORMAT,
            "version": 1,
            "settings_hash": key,
            "video": str(self.video),
            "clip_uid": self.clip_uid,
            "pattern": self.frames.pattern,
            "fps": self.fps,
            "source_fps": self.source_fps,
            "width": self.width,
            "height": self.height,
            "rotation": self.rotation,
            "decoder": self.decoder,
            "skipped": self.skipped,
            "times": [round(float(t), 6) for t in self.times],
            "brightness": [round(float(b), 3) for b in self.brightness],
        }

    @classmethod
    def load(cls, out_dir: str | os.PathLike[str]) -> DecodedVideo:
        """Read the index a decode wrote into ``out_dir``."""
        path = Path(out_dir) / INDEX_NAME
        data = read_json(path, FORMAT)
        try:
            times = np.asarray(data["times"], dtype=np.float64).reshape(-1)
            brightness = np.asarray(data["brightness"], dtype=np.float64).reshape(-1)
            return cls(
                video=Path(data["video"]),
                frames=FrameSource(Path(out_dir), str(data["pattern"])),
                clip_uid=str(data["clip_uid"]),
                times=times,
                fps=float(data["fps"]),
                source_fps=None if data["source_fps"] is None else float(data["source_fps"]),
                width=int(data["width"]),
                height=int(data["height"]),
                rotation=int(data["rotation"]),
                brightness=brightness,
                decoder=str(data["decoder"]),
                skipped=int(data.get("skipped", 0)),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(path, None, "a frame index written by egoloc", str(e)) from None


class _Unopened(InputError):
    """PyAV cannot open the file at all (OpenCV may still)."""


@dataclass
class _Picture:
    """One decoded picture: RGB uint8 ``(H, W, 3)`` as stored, its time, its rotation."""

    image: np.ndarray
    time: float
    rotation: int


def upright(image: np.ndarray, rotation: int) -> np.ndarray:
    """Apply a display rotation to a decoded picture.

    Args:
        image: ``(H, W, C)`` as decoded.
        rotation: degrees counter-clockwise (PyAV's ``VideoFrame.rotation``), a multiple of 90.

    Returns:
        The picture as it is meant to be seen (``(W, H, C)`` for a quarter turn).
    """
    k = int(round(rotation / 90.0)) % 4
    return np.ascontiguousarray(np.rot90(image, k)) if k else image


def _pyav_pictures(path: Path, stats: dict[str, Any]) -> Iterator[_Picture]:
    import av

    try:
        container = av.open(os.fspath(path))
    except (av.error.FFmpegError, UnicodeDecodeError) as e:
        raise _Unopened(path, None, _EXPECTED, str(e)) from None
    with container:
        if container.format.name == "image2" or container.format.name.endswith("_pipe"):
            raise InputError(path, None, "a video, not a still image", container.format.name)
        if not container.streams.video:
            raise InputError(path, "streams", "a video stream (the file has none)")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        rate = stream.average_rate or stream.guessed_rate
        stats["source_fps"] = float(rate) if rate else None
        stats["expected"] = int(stream.frames) or None
        index = 0
        try:
            for frame in container.decode(stream):
                t = frame.time
                if t is None:
                    t = index / stats["source_fps"] if stats["source_fps"] else float(index)
                index += 1
                try:
                    image = frame.to_ndarray(format="rgb24")
                except (av.error.FFmpegError, ValueError) as e:
                    stats["skipped"] += 1
                    log.warning("%s: picture %d not converted: %s", path, index, e)
                    continue
                yield _Picture(image, float(t), int(frame.rotation or 0))
        except av.error.FFmpegError as e:
            if index == 0:
                raise InputError(path, None, _EXPECTED, str(e)) from None
            stats["skipped"] += 1
            log.warning("%s: decoding stopped after %d pictures: %s", path, index, e)


def _opencv_pictures(path: Path, stats: dict[str, Any]) -> Iterator[_Picture]:
    capture = cv2.VideoCapture(os.fspath(path))
    try:
        if not capture.isOpened():
            raise InputError(path, None, _EXPECTED)
        fps = capture.get(cv2.CAP_PROP_FPS)
        stats["source_fps"] = float(fps) if fps and fps > 0 else None
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        stats["expected"] = count if count > 0 else None
        index = 0
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            t = index / stats["source_fps"] if stats["source_fps"] else float(index)
            index += 1
            # OpenCV's FFmpeg backend already applies the display rotation
            yield _Picture(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), t, 0)
    finally:
        capture.release()


def _pictures(path: Path, backend: str, stats: dict[str, Any]) -> Iterator[_Picture]:
    """Decoded pictures of ``path`` with the chosen backend (``auto``: PyAV, else OpenCV)."""
    if backend in ("auto", "pyav"):
        try:
            import av  # noqa: F401
        except ImportError:
            if backend == "pyav":
                raise InputError("--decoder", None, "PyAV installed (pip install av)") from None
            log.info("PyAV is not installed: decoding with OpenCV")
        else:
            stats["decoder"] = "pyav"
            try:
                yield from _pyav_pictures(path, stats)
                return
            except _Unopened as e:
                if backend == "pyav":
                    raise
                log.info("%s: PyAV cannot read it (%s), trying OpenCV", path, e)
                pyav_error = e
            stats["decoder"] = "opencv"
            try:
                yield from _opencv_pictures(path, stats)
            except InputError:
                raise pyav_error from None
            return
    stats["decoder"] = "opencv"
    yield from _opencv_pictures(path, stats)


def _fingerprint(video: Path, fps: float, max_side: int | None, clip_uid: str) -> str:
    st = video.stat()
    return settings_hash(
        FORMAT, str(video.resolve()), st.st_size, st.st_mtime_ns, fps, max_side, clip_uid
    )


def _shrink(image: np.ndarray, max_side: int | None) -> np.ndarray:
    h, w = image.shape[:2]
    if max_side is None or max(h, w) <= max_side:
        return image
    s = max_side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def decode_video(
    video: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    fps: float = CLIP_FPS,
    max_side: int | None = None,
    clip_uid: str = "video",
    backend: str = "auto",
    progress: bool = True,
    overwrite: bool = False,
) -> DecodedVideo:
    """Sample a video at ``fps`` into ``out_dir/clip_uid/`` (see the module docstring).

    Args:
        video: any container PyAV or OpenCV reads.
        out_dir: the frame folder's root (also holds ``video.json``).
        fps: the clip rate, frames per second.
        max_side: longest side of the stored frames in pixels (``None``: as decoded).
        clip_uid: name of the frames' folder.
        backend: ``"auto"``, ``"pyav"`` or ``"opencv"``.
        progress: show a progress bar.
        overwrite: decode again even when ``out_dir`` holds this video's frames.

    Returns:
        The decoded clip.

    Raises:
        InputError: a missing file, a file that is not a video, or a video without a frame.
    """
    video, out_dir = Path(video), Path(out_dir)
    if not video.is_file():
        raise InputError(video, None, "an existing video file")
    if not fps > 0:
        raise InputError("--fps", None, "a frame rate > 0", fps)
    if backend not in BACKENDS:
        raise InputError("--decoder", None, " or ".join(f'"{b}"' for b in BACKENDS), backend)
    if max_side is not None and max_side < 16:
        raise InputError("--max-side", None, "at least 16 pixels", max_side)
    key = _fingerprint(video, fps, max_side, clip_uid)
    index = out_dir / INDEX_NAME
    if not overwrite and index.is_file():
        try:
            if read_json(index).get("settings_hash") == key:
                log.info("%s: frames already decoded in %s", video, out_dir)
                return DecodedVideo.load(out_dir)
        except (InputError, AttributeError):
            log.warning("%s: unreadable frame index, decoding again", index)
    folder = out_dir / clip_uid
    if index.exists():
        index.unlink()
    if folder.is_dir():  # stale frames of another decode would be read as this clip's
        for old in folder.glob("*.jpg"):
            old.unlink()
    source = FrameSource(out_dir, DEFAULT_PATTERN)
    stats: dict[str, Any] = {"skipped": 0, "decoded": 0, "source_fps": None, "expected": None}
    times: list[float] = []
    brightness: list[float] = []
    rotation, size = 0, (0, 0)
    t0 = None
    target = 0
    bar = tqdm(desc=f"decode {video.name}", unit="frame", disable=not progress, leave=False)
    try:
        for picture in _pictures(video, backend, stats):
            stats["decoded"] += 1
            if bar.total is None and stats["expected"]:
                bar.total = stats["expected"]
            bar.update(1)
            t0 = picture.time if t0 is None else t0
            t = picture.time - t0
            tol = 0.5 / stats["source_fps"] if stats["source_fps"] else 1e-3
            if t < target / fps - tol:
                continue
            target = math.floor((t + tol) * fps) + 1
            image = _shrink(upright(picture.image, picture.rotation), max_side)
            rotation, size = picture.rotation, (image.shape[1], image.shape[0])
            with atomic_path(source.path(clip_uid, len(times))) as tmp:
                bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
                if not cv2.imwrite(os.fspath(tmp), bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
                    raise InputError(tmp, None, "a writable frame file")
            times.append(t)
            brightness.append(float(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).mean()))
    finally:
        bar.close()
    if not times:
        raise InputError(video, None, f"{_EXPECTED} with at least one frame", "no frame decoded")
    if stats["skipped"]:
        log.warning("%s: %d damaged pictures skipped", video, stats["skipped"])
    decoded = DecodedVideo(
        video=video,
        frames=source,
        clip_uid=clip_uid,
        times=np.asarray(times, dtype=np.float64),
        fps=float(fps),
        source_fps=stats["source_fps"],
        width=size[0],
        height=size[1],
        rotation=rotation,
        brightness=np.asarray(brightness, dtype=np.float64),
        decoder=stats["decoder"],
        skipped=stats["skipped"],
    )
    write_json(index, decoded.to_json(key))
    log.info(
        "%s: %d frames at %g fps (%.1f s, %dx%d, %s)",
        video,
        decoded.num_frames,
        fps,
        decoded.duration,
        size[0],
        size[1],
        decoded.decoder,
    )
    return decoded


def write_video(
    images: Iterable[np.ndarray],
    path: str | os.PathLike[str],
    fps: float = CLIP_FPS,
    *,
    codec: str = "libx264",
    rotation: int = 0,
    quality: int = 18,
) -> Path:
    """Encode RGB frames into a video file with PyAV (the container from the suffix), atomically.

    Args:
        images: RGB uint8 ``(H, W, 3)`` frames of one size, with even ``H`` and ``W``
            (the yuv420p pixel format halves the colour resolution).
        path: the output file, e.g. ``clip.mp4``.
        fps: frames per second.
        codec: an encoder PyAV has (``libx264``; ``mpeg4`` where it is missing).
        rotation: display rotation stored in the container, degrees counter-clockwise
            (what a phone records when held sideways); players and :func:`decode_video`
            turn the pictures by it.
        quality: the encoder's constant rate factor (lower is better; libx264 only).

    Returns:
        ``path``.
    """
    import av

    path = Path(path)
    rate = Fraction(fps).limit_denominator(1001)
    count = 0
    with atomic_path(path) as tmp, av.open(os.fspath(tmp), mode="w", format=None) as container:
        stream = None
        for image in images:
            image = np.asarray(image)
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise ValueError(f"write_video: expected RGB uint8 (H, W, 3), got {image.shape}")
            h, w = image.shape[:2]
            if stream is None:
                if h % 2 or w % 2:
                    raise ValueError(f"write_video: width and height must be even, got {w}x{h}")
                if codec not in av.codecs_available:
                    raise InputError("codec", None, "an encoder PyAV has", codec)
                options = {"crf": str(quality)} if codec == "libx264" else {}
                stream = container.add_stream(codec, rate=rate, options=options)
                stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
                if rotation:
                    stream.set_display_rotation(rotation)
            elif (h, w) != (stream.height, stream.width):
                raise ValueError(f"write_video: frame {count} is {w}x{h}, not the first's size")
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
            count += 1
        if stream is None:
            raise ValueError("write_video: no frames")
        for packet in stream.encode():
            container.mux(packet)
    return path
