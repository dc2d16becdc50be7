"""Write RealSense recordings without a camera: rs.software_device + rs.recorder (a .db3 file).

The tests synthesise colour and depth frames of a small scene and play the file back
through the real pyrealsense2 pipeline (see the environment notes).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from liverfsm.drivers.base import CameraIntrinsics


def _rs_intrinsics(rs, intr: CameraIntrinsics):
    out = rs.intrinsics()
    out.width, out.height = intr.width, intr.height
    out.fx, out.fy, out.ppx, out.ppy = intr.fx, intr.fy, intr.cx, intr.cy
    out.model = rs.distortion.none
    out.coeffs = [0.0] * 5
    return out


def write_recording(
    path: Path,
    color_frames: list[np.ndarray],
    depth_frames_mm: list[np.ndarray],
    color_intr: CameraIntrinsics,
    depth_intr: CameraIntrinsics,
    depth_unit_m: float = 0.0001,
    fps: int = 30,
) -> Path:
    """Record RGB8 colour and Z16 depth frames (depth given in mm) with their intrinsics."""
    import pyrealsense2 as rs

    path = Path(path)
    if path.exists():
        path.unlink()
    dev = rs.software_device()
    sensor = dev.add_sensor("Stereo Module")
    ds = rs.video_stream()
    ds.type, ds.index, ds.uid = rs.stream.depth, 0, 0
    ds.width, ds.height, ds.fps, ds.bpp, ds.fmt = depth_intr.width, depth_intr.height, fps, 2, rs.format.z16
    ds.intrinsics = _rs_intrinsics(rs, depth_intr)
    cs = rs.video_stream()
    cs.type, cs.index, cs.uid = rs.stream.color, 0, 1
    cs.width, cs.height, cs.fps, cs.bpp, cs.fmt = color_intr.width, color_intr.height, fps, 3, rs.format.rgb8
    cs.intrinsics = _rs_intrinsics(rs, color_intr)
    dprof = sensor.add_video_stream(ds)
    cprof = sensor.add_video_stream(cs)
    extr = rs.extrinsics()
    extr.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    extr.translation = [0.0, 0.0, 0.0]
    dprof.register_extrinsics_to(cprof, extr)
    sensor.add_read_only_option(rs.option.depth_units, depth_unit_m)
    dev.create_matcher(rs.matchers.dlr_c)
    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(len(color_frames) * 2 + 2)
    sensor.open([dprof, cprof])
    sensor.start(queue)
    for i, (rgb, depth_mm) in enumerate(zip(color_frames, depth_frames_mm)):
        z16 = np.clip(np.round(np.asarray(depth_mm) / (depth_unit_m * 1000.0)), 0, 65535).astype(np.uint16)
        for prof, pixels, bpp, width in (
            (dprof, z16, 2, depth_intr.width),
            (cprof, np.ascontiguousarray(rgb, dtype=np.uint8), 3, color_intr.width),
        ):
            f = rs.software_video_frame()
            f.pixels = pixels
            f.bpp = bpp
            f.stride = bpp * width
            f.timestamp = i * 1000.0 / fps
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = i
            f.profile = prof.as_video_stream_profile()
            sensor.on_video_frame(f)
        time.sleep(1.0 / fps)
    sensor.stop()
    sensor.close()
    del recorder  # the file is complete once the recorder is gone
    return path
