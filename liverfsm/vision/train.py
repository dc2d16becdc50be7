"""Training of the two HV U-Nets (full-vessel and branching-point) on a collected dataset.

The paper trained the classic U-Net for 1000 epochs with cross entropy and Adam, with flips,
rotations and additive Gaussian noise. On a shared 2-core CPU the budget is minutes, so the
network is small, the frames are downsampled once at load, augmentation runs on the small
frames, and training stops early when the validation Dice stops improving. Validation uses
whole phantoms (seeds) held out of the training set, so the reported figures are not of
frames the network has seen neighbours of.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.vision.dataset import FovOf, Frames, Manifest, load_frames, read_manifest
from liverfsm.vision.metrics import OverlapMetrics, overlap_metrics
from liverfsm.vision.scanner_augment import ScannerAugmentParams, scanner_augment
from liverfsm.vision.segment import EpochRecord, Segmenter, SegmenterMeta
from liverfsm.vision.unet import UNet, UNetConfig, count_parameters

ModelName = Literal["full", "branch"]


class AugmentParams(BaseModel):
    """Per-sample augmentation ranges (the paper's flips, rotation, noise; plus gain, contrast, speckle)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    flip_lr_p: float = Field(0.5, description="left-right flip; up-down is not physical for B-mode (depth)")
    rotation_deg: float = 12.0
    noise_sigma: tuple[float, float] = (0.0, 0.06)
    gain: tuple[float, float] = (0.6, 1.5)
    contrast: tuple[float, float] = (0.7, 1.4)
    speckle_blur_sigma_px: tuple[float, float] = (0.0, 0.9)
    speckle_blur_p: float = 0.4
    scanner: ScannerAugmentParams | None = Field(
        None, description="randomise what a scanner varies (liverfsm.vision.scanner_augment) before the steps above; on for the shipped weights"
    )


class TrainParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    model: ModelName
    epochs: int = Field(40, ge=1)
    samples_per_epoch: int | None = Field(1536, description="frames drawn per epoch (None: each frame once)")
    min_positive_share: float = Field(0.5, ge=0, le=1, description="at least this share of drawn frames has foreground")
    batch_size: int = 32
    lr: float = 4e-3
    weight_decay: float = 1e-5
    input_rows: int = 128
    input_cols: int = 64
    unet: UNetConfig = UNetConfig(base_channels=8)
    val_seeds: list[int] | None = Field(None, description="held-out phantoms for validation; default the last seed")
    patience: int = Field(10, description="epochs without a better validation Dice before stopping")
    max_minutes: float = Field(60.0, description="wall-clock budget; training stops after the epoch that crosses it")
    seed: int = 0
    threads: int = 2
    dice_loss_weight: float = 1.0
    augment: AugmentParams = AugmentParams()
    init_weights: Path | None = Field(None, description="start from these weights (e.g. the full-vessel model for the branch model)")
    twin_data: Path | None = Field(None, description="fine-tuning: a twin dataset whose training seeds are mixed in with the rig frames")
    twin_share: float = Field(0.5, ge=0, lt=1, description="fine-tuning: share of the frames drawn each epoch that come from twin_data")
    min_label_confidence: float = Field(0.5, ge=0, le=1, description="auto-labelled frames below this confidence are not trained on")
    val_rows: float = Field(0.2, gt=0, lt=1, description="one-session rig dataset: share of grid rows (the last ones) held out for validation")


class TrainResult(BaseModel):
    model_config = ConfigDict(frozen=True)

    weights: Path
    meta: Path
    val_metrics: OverlapMetrics
    epochs_run: int
    seconds: float
    n_params: int
    step_losses: list[float] = Field(description="training loss of every optimiser step, in order")


def augment_sample(
    image: np.ndarray, mask: np.ndarray, rng: np.random.Generator, p: AugmentParams, fov: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One augmented (image float32 in [0, ~1.5], mask bool) pair at the network's input size (``fov``: the probe's field of view)."""
    if p.scanner is not None:
        image, mask = scanner_augment(image, mask, rng, p.scanner, fov)
    img: np.ndarray = image.astype(np.float32) / 255.0
    m: np.ndarray = mask.astype(np.float32)
    rows, cols = img.shape
    if rng.random() < p.flip_lr_p:
        img, m = img[:, ::-1], m[:, ::-1]
    angle = float(rng.uniform(-p.rotation_deg, p.rotation_deg))
    if abs(angle) > 0.5:
        # rotate about the transducer centre (top middle), as a tilted probe would
        A = cv2.getRotationMatrix2D((cols / 2.0, 0.0), angle, 1.0)
        img = cv2.warpAffine(np.ascontiguousarray(img), A, (cols, rows), flags=cv2.INTER_LINEAR, borderValue=0.0)
        m = cv2.warpAffine(np.ascontiguousarray(m), A, (cols, rows), flags=cv2.INTER_LINEAR, borderValue=0.0)
    if rng.random() < p.speckle_blur_p:
        sigma = float(rng.uniform(*p.speckle_blur_sigma_px))
        if sigma > 0.05:
            img = cv2.GaussianBlur(np.ascontiguousarray(img), (0, 0), sigma)
    mean = float(img.mean())
    img = (img - mean) * float(rng.uniform(*p.contrast)) + mean
    img = img * float(rng.uniform(*p.gain))
    img = img + rng.normal(0.0, float(rng.uniform(*p.noise_sigma)), img.shape).astype(np.float32)
    return np.clip(img, 0.0, 2.0).astype(np.float32), m >= 0.5


def _batch_tensors(
    images: np.ndarray, masks: np.ndarray, idx: np.ndarray, rng: np.random.Generator | None, p: AugmentParams, fov: np.ndarray | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    if rng is None:
        x = images[idx].astype(np.float32) / 255.0
        y = masks[idx]
    else:
        pairs = [augment_sample(images[i], masks[i], rng, p, None if fov is None else fov[i]) for i in idx]
        x = np.stack([a for a, _ in pairs])
        y = np.stack([b for _, b in pairs])
    return torch.from_numpy(np.ascontiguousarray(x))[:, None], torch.from_numpy(np.ascontiguousarray(y)).long()


def loss_fn(logits: torch.Tensor, target: torch.Tensor, dice_weight: float) -> torch.Tensor:
    """Cross entropy (the paper's loss) plus a soft Dice term that counters the small foreground."""
    ce = F.cross_entropy(logits, target)
    if dice_weight <= 0:
        return ce
    prob = torch.softmax(logits, dim=1)[:, 1]
    t = target.float()
    inter = (prob * t).sum()
    soft_dice = (2 * inter + 1.0) / (prob.sum() + t.sum() + 1.0)
    return ce + dice_weight * (1.0 - soft_dice)


def sampling_weights(masks: np.ndarray, min_positive_share: float) -> np.ndarray:
    """Per-frame draw probabilities that give frames with foreground at least ``min_positive_share``.

    The branching-point mask is empty in most grid frames; drawn uniformly, the network would
    mostly learn to say "nothing here".
    """
    pos = masks.reshape(len(masks), -1).any(axis=1)
    w = np.ones(len(masks), dtype=float)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos and n_neg and n_pos / len(masks) < min_positive_share:
        w[pos] = min_positive_share / n_pos
        w[~pos] = (1.0 - min_positive_share) / n_neg
    return w / w.sum()


def predict_masks(net: UNet, images: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """Boolean masks at the input size for uint8 frames already at the network's size."""
    net.eval()
    out = []
    with torch.inference_mode():
        for s in range(0, len(images), batch_size):
            x = torch.from_numpy(images[s : s + batch_size].astype(np.float32) / 255.0)[:, None]
            out.append(net(x).argmax(dim=1).numpy().astype(bool))
    return np.concatenate(out) if out else np.zeros((0,) + images.shape[1:], bool)


def _progress_bar(epoch: int, epochs: int, done: int, total: int, loss: float) -> None:
    width = 24
    filled = int(width * done / max(total, 1))
    sys.stderr.write(f"\repoch {epoch}/{epochs} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} loss {loss:.4f}")
    sys.stderr.flush()


def _split_frames(dataset_dir: str | Path, p: TrainParams, fov_of: FovOf | None = None) -> tuple[Frames, Frames, str]:
    """Training and validation frames: whole seeds (phantoms or sessions) held out; a rig
    dataset of one session holds out its last grid rows instead (neighbouring rows look alike,
    so its validation figures flatter the model; collect a second session to validate on)."""
    manifest = read_manifest(dataset_dir)
    seeds = sorted({s.seed for s in manifest.shards if s.labels != "none"})
    if not seeds:
        raise ValueError(f"{dataset_dir}: no labelled frames (label a grid dataset with AutoLabel or `liverfsm dataset import`)")
    load = lambda **kw: load_frames(dataset_dir, p.input_rows, p.input_cols, min_confidence=p.min_label_confidence, fov_of=fov_of, **kw)  # noqa: E731
    if manifest.origin == "rig" and len(seeds) == 1 and p.val_seeds is None:
        rows = sorted({s.placement for s in manifest.shards if s.labels != "none"})
        if len(rows) < 2:
            raise ValueError(f"{dataset_dir}: one labelled grid row; need two or more to hold one out for validation")
        n_val = max(1, int(round(p.val_rows * len(rows))))
        train_rows, val_rows = rows[:-n_val], rows[-n_val:]
        return load(placements=train_rows), load(placements=val_rows), f"rows {train_rows[0]}-{train_rows[-1]} train, {val_rows[0]}-{val_rows[-1]} validate"
    val_seeds = p.val_seeds if p.val_seeds is not None else seeds[-1:]
    train_seeds = [s for s in seeds if s not in val_seeds] or seeds
    return load(seeds=train_seeds), load(seeds=val_seeds), f"seeds {train_seeds} train, {val_seeds} validate"


def train(
    model: ModelName,
    dataset_dir: str | Path,
    epochs: int | None = None,
    out_dir: str | Path = "logs/weights",
    seed: int | None = None,
    params: TrainParams | None = None,
    command: str | None = None,
    progress: bool = True,
    fov_of: FovOf | None = None,
) -> TrainResult:
    """Train one model on ``dataset_dir``; write ``<model>.pt`` (state_dict) and ``<model>.json``.

    ``fov_of``: twin profiles' fields of view (the scanner randomisation keeps the display black
    outside them); ``liverfsm train`` passes the twin's.

    ``epochs`` and ``seed`` override ``params`` when given; otherwise its values (defaults
    :class:`TrainParams`'s) stand.
    """
    given = {k: v for k, v in (("epochs", epochs), ("seed", seed)) if v is not None}
    p = (params or TrainParams(model=model)).model_copy(update={"model": model, **given})
    rng = _seed_everything(p)
    t_start = time.perf_counter()

    manifest = read_manifest(dataset_dir)
    frames_train, frames_val, split = _split_frames(dataset_dir, p, fov_of)
    n_own = len(_targets(frames_train, model))
    if p.twin_data is not None:
        frames_train, twin_note = _mix_in_twin(frames_train, p, fov_of)
        split += twin_note
    y_train, y_val = _targets(frames_train, model), _targets(frames_val, model)

    net = _initial_net(p)
    n_params = count_parameters(net)
    if progress:
        sys.stderr.write(f"training {model}: {len(y_train)} train frames, {len(y_val)} val frames ({split}), {n_params} params\n")
    best, history, step_losses = _fit(net, p, frames_train, y_train, n_own, frames_val, y_val, rng, t_start, progress)

    assert best.state is not None and best.metrics is not None
    net.load_state_dict(best.state)
    seconds = round(time.perf_counter() - t_start, 1)
    pt, js = _write_model(out_dir, p, manifest, best, history, n_params, seconds, command)
    return TrainResult(weights=pt, meta=js, val_metrics=best.metrics, epochs_run=len(history), seconds=seconds, n_params=n_params, step_losses=step_losses)


def _seed_everything(p: TrainParams) -> np.random.Generator:
    """Fix torch's threads, seed and determinism; return the numpy stream that draws and augments the batches."""
    torch.set_num_threads(p.threads)
    torch.manual_seed(p.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    return np.random.default_rng(p.seed)


def _targets(frames: Frames, model: ModelName) -> np.ndarray:
    """The masks ``model`` learns from ``frames``: full-vessel or branching-point."""
    return frames.full if model == "full" else frames.branch


def _mix_in_twin(frames_train: Frames, p: TrainParams, fov_of: FovOf | None) -> tuple[Frames, str]:
    """Fine-tuning: the rig's training frames followed by those of ``p.twin_data``'s training
    seeds (all but its last), and the note that the split's description gets."""
    assert p.twin_data is not None
    twin = read_manifest(p.twin_data)
    twin_seeds = sorted({s.seed for s in twin.shards})
    twin_train = load_frames(p.twin_data, p.input_rows, p.input_cols, seeds=twin_seeds[:-1] or twin_seeds, fov_of=fov_of)
    mixed = Frames(**{k: np.concatenate([getattr(frames_train, k), getattr(twin_train, k)]) for k in Frames.model_fields})
    n_twin = len(_targets(mixed, p.model)) - len(_targets(frames_train, p.model))
    return mixed, f"; twin frames mixed in: {n_twin} from {p.twin_data} at a {p.twin_share:.0%} share of each epoch's draws"


def _initial_net(p: TrainParams) -> UNet:
    """A fresh U-Net (initialised from torch's seeded stream), loaded from ``p.init_weights`` when given."""
    net = UNet(p.unet)
    if p.init_weights is not None:
        # the branching-point model starts from the full-vessel one: it already knows what a
        # vessel looks like and only has to learn which of them are near the confluence
        net.load_state_dict(torch.load(p.init_weights, map_location="cpu", weights_only=True))
    return net


def _draw_probabilities(y_train: np.ndarray, n_own: int, p: TrainParams) -> np.ndarray:
    """Per-frame draw probabilities (:func:`sampling_weights`); when twin frames follow the first
    ``n_own`` (fine-tuning), each group gets its stated share of the draws."""
    draw_p = sampling_weights(y_train, p.min_positive_share)
    if len(y_train) > n_own:
        draw_p = np.concatenate([
            (1.0 - p.twin_share) * sampling_weights(y_train[:n_own], p.min_positive_share),
            p.twin_share * sampling_weights(y_train[n_own:], p.min_positive_share),
        ])
    return draw_p


def _train_epoch(
    net: UNet, opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LRScheduler, frames_train: Frames, y_train: np.ndarray,
    order: np.ndarray, rng: np.random.Generator, p: TrainParams, epoch: int, progress: bool,
) -> list[float]:
    """One epoch of optimiser steps on augmented batches of the frames in ``order``; the loss of each step."""
    net.train()
    steps_per_epoch = int(np.ceil(len(order) / p.batch_size))
    losses: list[float] = []
    for b in range(steps_per_epoch):
        idx = order[b * p.batch_size : (b + 1) * p.batch_size]
        x, y = _batch_tensors(frames_train.images, y_train, idx, rng, p.augment, frames_train.fov)
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(net(x), y, p.dice_loss_weight)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if progress:
            _progress_bar(epoch, p.epochs, b + 1, steps_per_epoch, float(np.mean(losses[-20:])))
    return losses


def _epoch_record(epoch: int, losses: list[float], m: OverlapMetrics, t_epoch: float) -> EpochRecord:
    """The metadata file's line for one epoch (``t_epoch``: its start on the perf counter)."""
    return EpochRecord(
        epoch=epoch, train_loss=float(np.mean(losses)), val_precision=round(m.precision, 4), val_recall=round(m.recall, 4),
        val_dice=round(m.dice, 4), seconds=round(time.perf_counter() - t_epoch, 1),
    )


class _BestEpoch:
    """The weights and validation figures of the epoch with the best validation Dice so far,
    and how many epochs have passed without a better one."""

    def __init__(self) -> None:
        self.dice = -1.0
        self.state: dict[str, torch.Tensor] | None = None
        self.metrics: OverlapMetrics | None = None
        self.stale = 0

    def offer(self, net: UNet, m: OverlapMetrics) -> None:
        """Keep a copy of ``net``'s weights if ``m`` beats the best Dice; count a stale epoch otherwise."""
        if m.dice > self.dice:
            self.dice, self.metrics, self.stale = m.dice, m, 0
            self.state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        else:
            self.stale += 1


def _stop_reason(best: _BestEpoch, t_start: float, p: TrainParams) -> str | None:
    """Why training stops after this epoch (patience or the time budget), or None to go on."""
    if best.stale >= p.patience:
        return f"early stop: no better validation Dice for {p.patience} epochs\n"
    if (time.perf_counter() - t_start) / 60.0 > p.max_minutes:
        return f"stop: time budget of {p.max_minutes} min reached\n"
    return None


def _fit(
    net: UNet, p: TrainParams, frames_train: Frames, y_train: np.ndarray, n_own: int, frames_val: Frames, y_val: np.ndarray,
    rng: np.random.Generator, t_start: float, progress: bool,
) -> tuple[_BestEpoch, list[EpochRecord], list[float]]:
    """The training loop: AdamW under a one-cycle schedule, frames drawn by :func:`_draw_probabilities`
    (or each once), validated after every epoch until the patience or the time budget runs out.

    Returns the best epoch, every epoch's record and every optimiser step's loss.
    """
    opt = torch.optim.AdamW(net.parameters(), lr=p.lr, weight_decay=p.weight_decay)
    n_draw = p.samples_per_epoch or len(y_train)
    steps_per_epoch = int(np.ceil(n_draw / p.batch_size))
    draw_p = _draw_probabilities(y_train, n_own, p)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=p.lr, total_steps=max(1, p.epochs * steps_per_epoch), pct_start=0.1)
    best = _BestEpoch()
    history: list[EpochRecord] = []
    step_losses: list[float] = []
    for epoch in range(1, p.epochs + 1):
        t_epoch = time.perf_counter()
        order = rng.choice(len(y_train), size=n_draw, replace=True, p=draw_p) if p.samples_per_epoch else rng.permutation(len(y_train))
        losses = _train_epoch(net, opt, sched, frames_train, y_train, order, rng, p, epoch, progress)
        step_losses.extend(losses)
        m = overlap_metrics(predict_masks(net, frames_val.images), y_val)
        rec = _epoch_record(epoch, losses, m, t_epoch)
        history.append(rec)
        if progress:
            sys.stderr.write(f"  val P {m.precision:.3f} R {m.recall:.3f} Dice {m.dice:.3f} ({rec.seconds:.0f} s)\n")
        best.offer(net, m)
        stop = _stop_reason(best, t_start, p)
        if stop is not None:
            if progress:
                sys.stderr.write(stop)
            break
    return best, history, step_losses


def _write_model(
    out_dir: str | Path, p: TrainParams, manifest: Manifest, best: _BestEpoch, history: list[EpochRecord], n_params: int, seconds: float, command: str | None
) -> tuple[Path, Path]:
    """Write the best epoch's state_dict to ``<model>.pt`` and its :class:`SegmenterMeta` to ``<model>.json``."""
    assert best.state is not None and best.metrics is not None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pt, js = out / f"{p.model}.pt", out / f"{p.model}.json"
    torch.save(best.state, pt)
    meta = SegmenterMeta(
        name=p.model, unet=p.unet, input_rows=p.input_rows, input_cols=p.input_cols,
        frame_rows=manifest.frame_rows, frame_cols=manifest.frame_cols, pixel_spacing_mm=manifest.pixel_spacing_mm, data_manifest_hash=manifest.hash,
        val_metrics=best.metrics, n_params=n_params, epochs_run=len(history), train_seconds=seconds,
        command=command if command is not None else shlex.join(sys.argv), history=history,
    )
    js.write_text(meta.model_dump_json(indent=2))
    return pt, js


class EvalReport(BaseModel):
    """A segmenter's held-out figures: pooled over all pixels of all frames, and per frame."""

    model_config = ConfigDict(frozen=True)

    model: ModelName
    segmenter: str
    largest_component: bool
    n_frames: int
    n_frames_with_truth: int
    pooled: OverlapMetrics
    mean_precision: float = Field(description="mean over frames with truth pixels")
    mean_recall: float
    mean_dice: float
    portal_fp_fraction: float = Field(description="share of all predicted pixels that lie on portal veins")


class _Tally:
    """Pixel counts summed over frames, plus per-frame metrics of frames with truth."""

    def __init__(self) -> None:
        self.n_pred = self.n_truth = self.n_inter = self.n_portal = self.n_frames = 0
        self.per_frame: list[OverlapMetrics] = []

    def add(self, pred: np.ndarray, truth: np.ndarray, portal: np.ndarray) -> None:
        m = overlap_metrics(pred, truth)
        self.n_pred += m.n_pred
        self.n_truth += m.n_truth
        self.n_inter += m.n_intersection
        self.n_portal += int(np.logical_and(pred, portal).sum())
        self.n_frames += 1
        if m.n_truth > 0:
            self.per_frame.append(m)

    def report(self, model: ModelName, name: str, lcc: bool) -> "EvalReport":
        n_pred, n_truth, n_inter = self.n_pred, self.n_truth, self.n_inter
        pooled = OverlapMetrics(
            precision=1.0 if n_pred == 0 else n_inter / n_pred,
            recall=1.0 if n_truth == 0 else n_inter / n_truth,
            dice=1.0 if n_pred + n_truth == 0 else 2 * n_inter / (n_pred + n_truth),
            n_pred=n_pred,
            n_truth=n_truth,
            n_intersection=n_inter,
        )

        def mean(field: str) -> float:
            return float(np.mean([getattr(m, field) for m in self.per_frame])) if self.per_frame else float("nan")

        return EvalReport(
            model=model,
            segmenter=name,
            largest_component=lcc,
            n_frames=self.n_frames,
            n_frames_with_truth=len(self.per_frame),
            pooled=pooled,
            mean_precision=mean("precision"),
            mean_recall=mean("recall"),
            mean_dice=mean("dice"),
            portal_fp_fraction=0.0 if n_pred == 0 else self.n_portal / n_pred,
        )


def evaluate(segmenter: Segmenter, dataset_dir: str | Path, model: ModelName, name: str, batch_size: int = 32) -> tuple[EvalReport, EvalReport]:
    """Score ``segmenter`` on every full-resolution frame of a (held-out) dataset.

    Returns the report of the raw masks and of the masks after :func:`largest_component`
    (what HVSearch uses), from one segmentation pass.
    """
    from liverfsm.vision.dataset import shard_masks
    from liverfsm.vision.segment import largest_component

    manifest = read_manifest(dataset_dir)
    raw, lcc = _Tally(), _Tally()
    for shard in manifest.shards:
        if shard.n_frames == 0:
            continue
        with np.load(Path(dataset_dir) / shard.file) as z:
            images = z["images"]
            full, branch, portal_all = shard_masks(z)
        for s in range(0, len(images), batch_size):
            pred = segmenter.segment(images[s : s + batch_size])
            truth = full[s : s + batch_size] if model == "full" else branch[s : s + batch_size]
            portal = portal_all[s : s + batch_size]
            for p_i, t_i, pv_i in zip(pred, truth, portal):
                raw.add(p_i, t_i, pv_i)
                lcc.add(largest_component(p_i), t_i, pv_i)
    return raw.report(model, name, False), lcc.report(model, name, True)
