"""``liverfsm segment`` on twin frames written as PNGs and as a video the test writes with
OpenCV, scored against the twin's labels; bad input exits 2 with the path in the message."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from liverfsm.cli import main
from liverfsm.drivers.sim.collect import pressed_probe_pose
from liverfsm.vision.dataset import HV_LABELS, file_sha256
from liverfsm.vision.metrics import dice
from liverfsm.vision.segment import WEIGHTS_PACKAGE

N_FRAMES = 8


@pytest.fixture(scope="module")
def twin_frames() -> tuple[np.ndarray, np.ndarray]:
    """Eight bench frames 3 mm apart across the confluence of an unseen phantom, with HV truth."""
    from liverfsm.drivers.sim.phantom import make_phantom
    from liverfsm.drivers.sim.ultrasound import UltrasoundSim, visible_labels
    from liverfsm.drivers.sim.profiles import ultrasound_params_for

    phantom = make_phantom(321)
    sim = UltrasoundSim(phantom, ultrasound_params_for("bench"), seed=5)
    c = np.asarray(phantom.confluence_mm, dtype=float)
    images, truth = [], []
    for i in range(N_FRAMES):
        T = pressed_probe_pose(phantom, c[0] + 3.0 * (i - N_FRAMES / 2), c[1], 0.0, 20.0, sim.params.deformation)
        image, label = sim.render(T, 20.0, with_labels=True)
        images.append(image)
        truth.append(np.isin(visible_labels(label), HV_LABELS))
    return np.stack(images), np.stack(truth)


def _masks(out: Path) -> np.ndarray:
    files = sorted((out / "masks").glob("*.png"))
    return np.stack([cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 127 for f in files])


def test_segment_png_folder_matches_twin_truth(twin_frames: tuple[np.ndarray, np.ndarray], tmp_path: Path) -> None:
    images, truth = twin_frames
    src = tmp_path / "frames"
    src.mkdir()
    for i, im in enumerate(images):
        cv2.imwrite(str(src / f"f{i:02d}.png"), im)
    out = tmp_path / "out"
    assert main(["segment", str(src), "--out", str(out)]) == 0
    masks = _masks(out)
    assert masks.shape == truth.shape
    # the shipped full model scores Dice ~0.95 on unseen twin phantoms
    assert dice(masks, truth) > 0.8
    report = json.loads((out / "segment.json").read_text())
    from importlib import resources

    with resources.as_file(resources.files(WEIGHTS_PACKAGE) / "weights" / "full.pt") as pt:
        sha = file_sha256(pt)
    assert report["complete"] and report["model"]["model"] == "full" and report["model"]["version"] == sha[:16]
    assert [f["name"] for f in report["frames"]] == [f"f{i:02d}" for i in range(N_FRAMES)]
    assert [f["foreground_px"] for f in report["frames"]] == [int(m.sum()) for m in masks]
    cap = cv2.VideoCapture(str(out / "overlay.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == N_FRAMES


def test_segment_video_written_by_opencv(twin_frames: tuple[np.ndarray, np.ndarray], tmp_path: Path) -> None:
    images, truth = twin_frames
    video = tmp_path / "scan.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 12.0, (images.shape[2], images.shape[1]), True)
    for im in images:
        writer.write(cv2.cvtColor(im, cv2.COLOR_GRAY2BGR))
    writer.release()
    out = tmp_path / "out"
    assert main(["segment", str(video), "--model", "branch", "--out", str(out), "--overlay", "overlay.avi"]) == 0
    masks = _masks(out)
    assert masks.shape == truth.shape
    # branch masks are one component each (as HVSearch uses them) and lie on hepatic veins
    for m in masks:
        assert cv2.connectedComponents(m.astype(np.uint8))[0] <= 2
    assert masks.any()
    assert (masks & truth).sum() / max(masks.sum(), 1) > 0.7
    report = json.loads((out / "segment.json").read_text())
    assert report["source_kind"] == "video" and report["largest_component"] and len(report["frames"]) == N_FRAMES
    # the same frames as PNGs through the classical baseline: a different model, recorded as such
    out2 = tmp_path / "out2"
    assert main(["segment", str(video), "--segmenter", "classical", "--out", str(out2), "--max-frames", "3"]) == 0
    assert json.loads((out2 / "segment.json").read_text())["model"]["version"] == "classical"
    assert len(_masks(out2)) == 3


def test_segment_bad_input_exits_2(twin_frames: tuple[np.ndarray, np.ndarray], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    images, _ = twin_frames
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["segment", str(empty), "--out", str(tmp_path / "o1")]) == 2
    assert f"{empty}: no PNG/JPEG frames" in capsys.readouterr().err

    notes = tmp_path / "notes"
    notes.mkdir()
    cv2.imwrite(str(notes / "a.png"), images[0])
    (notes / "readme.txt").write_text("not a frame")
    assert main(["segment", str(notes), "--out", str(tmp_path / "o2")]) == 2
    assert "readme.txt" in capsys.readouterr().err

    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "b.png").write_text("this is text")
    assert main(["segment", str(fake), "--out", str(tmp_path / "o3")]) == 2
    assert f"{fake / 'b.png'}: not an image" in capsys.readouterr().err

    text = tmp_path / "clip.mp4"
    text.write_text("not a video")
    assert main(["segment", str(text), "--out", str(tmp_path / "o4")]) == 2
    assert f"{text}: not an image or a video" in capsys.readouterr().err

    small = tmp_path / "small"
    small.mkdir()
    for i in range(2):
        cv2.imwrite(str(small / f"s{i}.png"), cv2.resize(images[i], (100, 200)))
    assert main(["segment", str(small), "--out", str(tmp_path / "o5")]) == 2
    err = capsys.readouterr().err
    assert "200 x 100 px" in err and "300 x 160" in err and "--resize" in err
    assert not (tmp_path / "o5").exists()  # refused before anything is written
    assert main(["segment", str(small), "--out", str(tmp_path / "o6"), "--resize"]) == 0
    assert _masks(tmp_path / "o6").shape == (2, 300, 160)

    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "a.png"), images[0])
    cv2.imwrite(str(mixed / "b.png"), images[1][:200])
    assert main(["segment", str(mixed), "--out", str(tmp_path / "o7"), "--resize"]) == 2
    assert f"{mixed / 'b.png'}: frame is 200 x 160 px" in capsys.readouterr().err

    assert main(["segment", str(notes), "--weights", str(tmp_path), "--out", str(tmp_path / "o8")]) == 2
    assert "missing full.pt, full.json" in capsys.readouterr().err
