"""The bench's collect-label-train loop: Slicer sequence files (read back by ITK's own NRRD
reader), export/import of a rig dataset's masks, the collect mission on the hardware backend,
and (slow) the whole loop on the sim: collect a grid, auto-label after a registration (Dice
against the twin's truth), export/import unchanged, fine-tune one epoch mixed with twin frames."""

from __future__ import annotations

import gzip
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import SimpleITK as sitk

from liverfsm.cli import main
from liverfsm.vision.dataset import read_manifest
from liverfsm.vision.dataset_io import export_dataset, import_labels
from liverfsm.vision.rig_dataset import RigDatasetWriter, load_shard, relabel_shard
from liverfsm.vision.seq_nrrd import read_sequence, write_sequence

ROOT = Path(__file__).resolve().parents[2]
COLLECT = ROOT / "missions" / "collect_grid.yaml"


def test_seq_nrrd_is_read_by_itk_and_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (5, 30, 20), dtype=np.uint8)
    t = np.array([0.0, 0.5, 1.25, 2.0, 3.5])
    path = tmp_path / "f.seq.nrrd"
    write_sequence(path, frames, (0.5, 0.25), t)
    back, values, fields = read_sequence(path)
    assert np.array_equal(back, frames) and values == pytest.approx(t.tolist())
    assert fields["kinds"] == "list domain domain domain" and fields["DataNodeClassName"] == "vtkMRMLScalarVolumeNode"
    # an independent reader: ITK sees 20 x 30 x 1 voxels of 5 components, I along columns at 0.25 mm
    img = sitk.ReadImage(str(path))
    assert img.GetSize() == (20, 30, 1) and img.GetNumberOfComponentsPerPixel() == 5
    assert img.GetSpacing() == pytest.approx((0.25, 0.5, 1.0))
    arr = sitk.GetArrayFromImage(img)  # (K, J, I, list)
    assert np.array_equal(np.moveaxis(arr[0], -1, 0), frames)
    # newer Slicer writes the list axis last: read that layout too
    last = tmp_path / "last.seq.nrrd"
    header = (
        "NRRD0004\ntype: unsigned char\ndimension: 4\nsizes: 20 30 1 5\nkinds: domain domain domain list\n"
        f"encoding: gzip\naxis 3 index values:={' '.join(map(str, t))}\n\n"
    )
    last.write_bytes(header.encode() + gzip.compress(np.ascontiguousarray(frames[:, None]).tobytes()))
    back2, values2, _ = read_sequence(last)
    assert np.array_equal(back2, frames) and values2 == pytest.approx(t.tolist())


def _rig_dataset(folder: Path, rows: int = 2, cols: int = 3) -> Path:
    rng = np.random.default_rng(1)
    writer = RigDatasetWriter(folder, (40, 24), (0.5, 0.5), session=0, backend="test")
    for r in range(rows):
        images = [rng.integers(0, 256, (40, 24), dtype=np.uint8) for _ in range(cols)]
        poses = [np.eye(4) for _ in range(cols)]
        writer.add_row(r, images, poses, [20.0] * cols, [float(r * cols + i) for i in range(cols)])
    for shard in read_manifest(folder).shards:
        full = rng.random((shard.n_frames, 40, 24)) < 0.2
        relabel_shard(folder, shard, full, full & (rng.random(full.shape) < 0.5), rng.random(shard.n_frames), "auto")
    return folder


def _masks(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {s.file: (load_shard(folder, s)["full"], load_shard(folder, s)["branch"]) for s in read_manifest(folder).shards}


@pytest.mark.parametrize("fmt", ["png", "slicer"])
def test_export_import_leaves_masks_unchanged_and_edits_land(tmp_path: Path, fmt: str) -> None:
    ds = _rig_dataset(tmp_path / "ds")
    before = _masks(ds)
    out = tmp_path / "export"
    assert main(["dataset", "export", str(ds), "--to", str(out), "--format", fmt]) == 0
    index = json.loads((out / "frames.json").read_text())
    assert len(index["frames"]) == 6 and index["frames"][0]["labels"] == "auto"
    assert main(["dataset", "import", str(ds), "--from", str(out)]) == 0
    after = _masks(ds)
    for name, (full, branch) in before.items():
        assert np.array_equal(after[name][0], full) and np.array_equal(after[name][1], branch)
    m = read_manifest(ds)
    assert {s.labels for s in m.shards} == {"manual"}
    # a hand edit of one frame's mask comes back into its shard, and only there
    key = index["frames"][4]["key"]
    if fmt == "png":
        cv2.imwrite(str(out / "masks" / f"{key}.png"), np.full((40, 24), 255, np.uint8))
    else:
        lab, t, _ = read_sequence(out / "labels.seq.nrrd")
        lab[4] = 1
        write_sequence(out / "labels.seq.nrrd", lab, (0.5, 0.5), np.asarray(t), labelmap=True)
    assert import_labels(ds, out) == 6
    edited = _masks(ds)
    shard = index["frames"][4]["shard"]
    assert edited[shard][0][index["frames"][4]["index"]].all()
    assert sum(int(f.sum()) for f, _ in edited.values()) > sum(int(f.sum()) for f, _ in after.values())


def test_import_refuses_bad_masks_and_changes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = _rig_dataset(tmp_path / "ds")
    out = tmp_path / "export"
    export_dataset(ds, out, "png")
    hash_before = read_manifest(ds).hash
    key = json.loads((out / "frames.json").read_text())["frames"][2]["key"]
    cv2.imwrite(str(out / "masks" / f"{key}.png"), np.zeros((10, 10), np.uint8))
    assert main(["dataset", "import", str(ds), "--from", str(out)]) == 2
    assert f"masks/{key}.png: mask is 10 x 10 px, the frames 40 x 24" in capsys.readouterr().err
    (out / "masks" / f"{key}.png").unlink()
    assert main(["dataset", "import", str(ds), "--from", str(out)]) == 2
    assert "missing mask" in capsys.readouterr().err
    assert read_manifest(ds).hash == hash_before
    assert main(["dataset", "export", str(ds), "--to", str(out)]) == 2  # not empty
    assert main(["dataset", "import", str(ds), "--from", str(tmp_path)]) == 2
    assert "no frames.json" in capsys.readouterr().err


def test_collect_mission_validates_on_the_hardware_backend(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """As on the bench (drivers of missions/liver_followup_ur5e.yaml, the CT's files as inputs)."""
    import SimpleITK as sitk  # noqa: F811

    from liverfsm.drivers.base import Calibration
    from liverfsm.drivers.calibration import save_calibration

    label = sitk.Image(40, 40, 40, sitk.sitkUInt8)
    label[20, 20, 20] = 1
    sitk.WriteImage(label, str(tmp_path / "hv_label.nii.gz"))
    sitk.WriteImage(sitk.Cast(label, sitk.sitkInt16), str(tmp_path / "ct.nii.gz"))
    calibration = save_calibration(Calibration(us_spacing_mm=(0.5, 0.5)), tmp_path / "calibration.yaml")
    drivers = f"drivers={{backend: hardware, robot: {{host: 127.0.0.5}}, camera: {{serial: '000000000000'}}, probe: {{source: 0}}, calibration_file: {calibration}}}"
    args = ["validate", str(COLLECT), "--set", drivers, "--set", f"inputs.ct={{file: {tmp_path / 'ct.nii.gz'}}}", "--set", f"inputs.hv_label={{file: {tmp_path / 'hv_label.nii.gz'}}}"]
    assert main(args) == 0
    assert "ok (14 states" in capsys.readouterr().out
    assert main([*args, "--set", "states.GridScan.params.grid=[0, 50]"]) == 2
    assert "states.GridScan.params.grid[0]: must be greater than or equal to 1" in capsys.readouterr().err


@pytest.mark.slow
def test_collect_label_train_loop_on_the_sim(tmp_path: Path) -> None:
    from importlib import resources

    from liverfsm.drivers.sim.collect import collect_dataset
    from liverfsm.vision.segment import WEIGHTS_PACKAGE, UNetSegmenter
    from liverfsm.vision.train import TrainParams, train

    from tests.recording.helpers import Rrd, context_value

    run = tmp_path / "run"
    grid = ["--set", "states.GridScan.params.grid=[4, 5]", "--set", "states.GridScan.params.spacing_mm=[6, 6]"]
    proc = subprocess.run([sys.executable, "-m", "liverfsm", "run", str(COLLECT), "--autonomy", "full", "--out", str(run), *grid],
                          cwd=ROOT, capture_output=True, text=True, timeout=480)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["final_state"] == "Done"
    ds = run / "dataset"
    m = read_manifest(ds)
    assert m.origin == "rig" and m.n_frames == 20 and len(m.shards) == 4 and {s.labels for s in m.shards} == {"auto"}
    for shard in m.shards:
        a = load_shard(ds, shard)
        assert np.all(np.abs(a["forces_n"] - 20.0) < 2.0)  # frames at the held contact force
        assert np.all(np.diff(a["times_s"]) > 0) and a["T_base_from_probe"].shape == (5, 4, 4)
        assert a["truth_labels"].shape == a["images"].shape
    # the auto-labels against the twin's truth (measured 0.85 pooled on this trial)
    labels = context_value(run, "auto_labels")
    assert labels["frames"] == 20 and labels["truth"]["dice"] > 0.7
    # reviewable in rerun: every labelled frame's confidence is a plot point
    _, conf = Rrd(run / "run.rrd").scalars("plots/auto_label/confidence")
    assert len(conf) == 20 and np.all((conf >= 0) & (conf <= 1))
    # export for hand labelling and import back: unchanged
    before = _masks(ds)
    assert main(["dataset", "export", str(ds), "--to", str(tmp_path / "png")]) == 0
    assert main(["dataset", "import", str(ds), "--from", str(tmp_path / "png")]) == 0
    for name, (full, branch) in _masks(ds).items():
        assert np.array_equal(full, before[name][0]) and np.array_equal(branch, before[name][1])
    # fine-tune the shipped full model one epoch on these frames, half the draws twin frames
    twin = tmp_path / "twin"
    collect_dataset(twin, seeds=[11, 12], profiles=["ideal"], grid=(3, 4), spacing_mm=(5.0, 6.0), progress=False)
    with resources.as_file(resources.files(WEIGHTS_PACKAGE) / "weights" / "full.pt") as shipped:
        params = TrainParams(model="full", epochs=1, samples_per_epoch=32, batch_size=8, lr=1e-3, init_weights=shipped, twin_data=twin, twin_share=0.5)
        result = train("full", ds, out_dir=tmp_path / "w", params=params, command="test", progress=False)
        tuned = UNetSegmenter.from_files(result.weights, result.meta)
        assert tuned.identity().version != UNetSegmenter.from_files(shipped, shipped.with_suffix(".json")).identity().version
    assert len(result.step_losses) == 4 and result.val_metrics.dice > 0.6
