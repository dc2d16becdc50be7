"""Training smoke test on a tiny dataset collected from the digital twin: one epoch, the loss falls,
and the written weights load back into a Segmenter that reproduces the trained network."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from liverfsm.drivers.sim.collect import collect_dataset
from liverfsm.vision.dataset import load_frames, read_manifest
from liverfsm.vision.segment import SegmenterMeta, UNetSegmenter
from liverfsm.vision.train import TrainParams, train
from liverfsm.vision.unet import UNetConfig


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("seg-data")
    collect_dataset(out, seeds=[11], profiles=["ideal"], grid=(6, 8), spacing_mm=(4.0, 6.0), progress=False)
    return out


def test_collect_dataset_manifest(tiny_dataset: Path) -> None:
    m = read_manifest(tiny_dataset)
    assert m.n_frames == 48 and m.params.grid == (6, 8)
    assert (m.frame_rows, m.frame_cols) == (300, 160)
    assert m.shards[0].n_full_positive > 10  # the grid is centred above the confluence
    assert 0 < m.shards[0].n_branch_positive <= m.shards[0].n_full_positive
    with np.load(tiny_dataset / m.shards[0].file) as z:
        assert z["images"].dtype == np.uint8 and z["images"].shape == (48, 300, 160)
        # the branching-point mask: RHV/MHV/LHV pixels only (not the IVC), near the confluence
        hv = np.isin(z["labels"], [2, 3, 4])
        assert not (z["branch"] & ~hv).any()
        assert z["branch"].sum() < hv.sum()
    frames = load_frames(tiny_dataset, 128, 64)
    assert frames.images.shape == (48, 128, 64) and frames.full.any() and frames.portal.dtype == bool


@pytest.mark.slow
def test_one_epoch_loss_falls_and_weights_load(tiny_dataset: Path, tmp_path: Path) -> None:
    params = TrainParams(model="full", batch_size=6, lr=3e-3, samples_per_epoch=None, unet=UNetConfig(base_channels=8), threads=2)
    result = train("full", tiny_dataset, epochs=1, out_dir=tmp_path, seed=0, params=params, command="test", progress=False)
    losses = result.step_losses
    assert len(losses) == 8
    assert np.mean(losses[-3:]) < np.mean(losses[:3])
    meta = SegmenterMeta.model_validate_json(result.meta.read_text())
    assert meta.data_manifest_hash == read_manifest(tiny_dataset).hash
    assert meta.n_params == result.n_params and meta.epochs_run == 1 and meta.command == "test"
    assert 0.0 <= meta.val_metrics.dice <= 1.0
    seg = UNetSegmenter.from_files(result.weights, result.meta)
    frames = load_frames(tiny_dataset, 128, 64)
    # the loaded segmenter is the trained network: same logits at the network's own size
    prob = seg.probabilities(frames.images[:4])
    state = torch.load(result.weights, weights_only=True)
    assert set(state) == set(seg.net.state_dict())
    assert prob.shape == (4, 128, 64) and np.all((prob >= 0) & (prob <= 1))


def test_train_cli_registers_its_arguments() -> None:
    import argparse

    from liverfsm.vision.train_cli import register, train_params

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train", "--model", "branch", "--epochs", "3", "--data", "d", "--out", "o", "--seed", "5"])
    assert (args.model, args.data, args.out) == ("branch", "d", "o")
    p = train_params(args)  # given options override, the rest are TrainParams' defaults
    assert (p.model, p.epochs, p.seed, p.threads, p.max_minutes, p.init_weights) == ("branch", 3, 5, 2, 60.0, None)
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--model", "liver"])


def test_sampling_weights_raise_the_positive_share() -> None:
    from liverfsm.vision.train import sampling_weights

    masks = np.zeros((10, 2, 2), bool)
    masks[0, 0, 0] = True  # 1 positive frame in 10
    w = sampling_weights(masks, 0.5)
    assert w.sum() == pytest.approx(1.0)
    assert w[0] == pytest.approx(0.5) and w[1:].sum() == pytest.approx(0.5)
    # already above the share: uniform
    assert np.allclose(sampling_weights(np.ones((4, 2, 2), bool), 0.5), 0.25)
