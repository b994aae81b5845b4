"""Episode recordings of the active view: an animated GIF (PIL) or an H.264 MP4 through the ffmpeg
binary that the imageio-ffmpeg wheel ships (a pinned requirement: no system ffmpeg needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from schemas.errors import RTCacheError

FORMATS = (".gif", ".mp4")
FPS = 10  # the control rate: one video frame per executed action


def check_record_path(path: str) -> None:
    """Refuse a format we cannot write, or a folder that is not there, before the episode runs."""
    out = Path(path)
    if out.suffix.lower() not in FORMATS:
        raise RTCacheError(f"{path}: --record writes {' or '.join(FORMATS)}, not {out.suffix or 'a file without a suffix'}")
    if not out.parent.is_dir():
        raise RTCacheError(f"{path}: folder {out.parent} does not exist")
    if out.is_dir():
        raise RTCacheError(f"{path}: is a folder, not a file to write")


def write_recording(path: str, frames: Sequence[np.ndarray], steps_per_frame: int = 1) -> None:
    """Each frame is what the controller saw at a decision; it stays on screen for the actions that
    decision replayed (`steps_per_frame`), so the recording plays at the control rate."""
    check_record_path(path)
    if not frames:
        raise RTCacheError(f"{path}: the episode rendered no frames to record")
    hold = max(1, int(steps_per_frame))
    if Path(path).suffix.lower() == ".gif":
        from PIL import Image

        imgs = [Image.fromarray(frame) for frame in frames]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / FPS * hold), loop=0)
        return
    import imageio_ffmpeg

    Path(path).unlink(missing_ok=True)  # so a failed write cannot leave an older video looking new
    height, width = frames[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(
        path,
        (width, height),
        fps=FPS,
        codec="libx264",
        pix_fmt_out="yuv420p",
        quality=None,
        output_params=["-crf", "18"],
        macro_block_size=2,
        ffmpeg_log_level="error",
    )
    try:
        writer.send(None)
        for frame in frames:
            data = np.ascontiguousarray(frame[..., :3], dtype=np.uint8)
            for _ in range(hold):
                writer.send(data)
    except (OSError, RuntimeError) as exc:
        raise RTCacheError(f"{path}: ffmpeg could not write the video ({str(exc).splitlines()[0]})") from None
    finally:
        writer.close()
    if not Path(path).is_file() or Path(path).stat().st_size == 0:  # ffmpeg can fail without raising
        raise RTCacheError(f"{path}: ffmpeg wrote no video")
