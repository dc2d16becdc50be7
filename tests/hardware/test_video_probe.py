"""VideoProbe on a video file the test writes with cv2.VideoWriter (MJPG in AVI)."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from liverfsm.cancel import CancelScope
from liverfsm.drivers.base import Calibration
from liverfsm.drivers.monitors import FrameStall, FrameStallParams
from liverfsm.drivers.video_probe import ProbeError, VideoProbe, VideoProbeSettings
from liverfsm.watchdog import Watchdogs

FPS = 20.0
N = 12
W, H = 160, 120
CROP = (40, 20, 80, 90)  # x, y, w, h: the B-mode sector inside the scanner's screen


def level(i: int) -> int:
    return 20 + 15 * i


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("probe") / "scan.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert writer.isOpened()
    for i in range(N):
        img = np.full((H, W, 3), 255, np.uint8)  # the scanner's UI around the image
        x, y, w, h = CROP
        img[y : y + h, x : x + w] = level(i)
        writer.write(img)
    writer.release()
    return path


def test_frames_are_cropped_timestamped_and_newer_on_request(video: Path) -> None:
    cal = Calibration(us_spacing_mm=(0.25, 0.3), us_crop=CROP)
    probe = VideoProbe(VideoProbeSettings(source=str(video)), cal)
    probe.open()
    try:
        frames = [probe.frame()]
        for _ in range(5):
            frames.append(probe.frame(newer_than_s=frames[-1].t_s))
            assert probe.clock.now() - frames[-1].t_s < 1.5 / FPS  # fresh, not a buffered old one
    finally:
        probe.close()
    for f in frames:
        assert f.image.shape == (CROP[3], CROP[2]) and f.image.dtype == np.uint8
        assert f.spacing_mm == (0.25, 0.3)
        assert np.array_equal(f.T_base_from_probe, np.eye(4))
    ts = np.array([f.t_s for f in frames])
    assert np.all(np.diff(ts) > 0)
    # paced at the file's 20 fps: consecutive frames about 50 ms apart
    assert np.median(np.diff(ts)) == pytest.approx(1.0 / FPS, abs=0.02)
    # the content is the frame the time says: intensity climbs 15 per frame (MJPG is lossy)
    means = np.array([f.image.mean() for f in frames])
    assert np.allclose(np.diff(means), 15.0, atol=3.0)  # consecutive frames, none skipped or repeated
    first = round((means[0] - level(0)) / 15.0)
    assert means[0] == pytest.approx(level(first), abs=3.0)


def test_a_stalled_feed_raises_and_trips_the_frame_stall_watchdog(video: Path) -> None:
    scope = CancelScope()
    dogs = Watchdogs([FrameStall("frame_stall", FrameStallParams(max_age_s=0.3))], scope)
    probe = VideoProbe(VideoProbeSettings(source=str(video), frame_timeout_s=0.5), watchdogs=dogs, scope=scope)
    probe.open()
    try:
        last = probe.frame()
        while True:  # read to the end of the file
            try:
                last = probe.frame(newer_than_s=last.t_s)
            except ProbeError as e:
                assert "ended" in str(e)
                break
        assert probe.frames_read == N
        assert not dogs.trips
        time.sleep(0.6)  # no frame arrives; the heartbeat reports the age
        assert dogs.trips and dogs.trips[0].monitor == "frame_stall"
        assert dogs.trips[0].value > 0.3
        assert scope.is_cancelled()
    finally:
        probe.close()


def test_open_errors_are_clear(tmp_path: Path, video: Path) -> None:
    with pytest.raises(ProbeError, match="not found"):
        VideoProbe(VideoProbeSettings(source=str(tmp_path / "none.avi"))).open()
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video" * 100)
    with pytest.raises(ProbeError, match="cannot open|no frame"):
        VideoProbe(VideoProbeSettings(source=str(junk))).open()
    with pytest.raises(ProbeError, match="outside"):
        VideoProbe(VideoProbeSettings(source=str(video), crop=(100, 0, 100, 50))).open()
