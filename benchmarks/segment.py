"""HV segmenters: inference speed, and (with --quality) held-out quality on the digital twin.

Speed: .venv/bin/python benchmarks/segment.py [--repeats N]
  median and p90 ms per frame, batch 1 and 16, torch threads 1 and 2; issue 4 asks a median of
  at most 10 ms per frame at the default input size. Frames are random at the default
  300 x 160 size (the speed does not depend on content).
Quality: .venv/bin/python benchmarks/segment.py --quality [--out logs/seg/heldout.json]
  collects the held-out sets if missing (unseen phantoms and placements, ``bench`` profile:
  a grid sweep, and Acquire-like 61-frame sweeps over the confluence, the paper's test set),
  then prints pooled and per-frame precision/recall/Dice and the portal-vein false-positive
  fraction for the shipped U-Nets and the classical baseline.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from liverfsm.vision.segment import ClassicalSegmenter, Segmenter, UNetSegmenter, largest_component, package_weights_exist


def time_per_frame(seg: Segmenter, frames: np.ndarray, repeats: int, post_lcc: bool = False) -> tuple[float, float]:
    for _ in range(3):
        seg.segment(frames)
    per_frame = []
    for _ in range(repeats):
        t = time.perf_counter()
        m = seg.segment(frames)
        if post_lcc:
            largest_component(m)
        per_frame.append((time.perf_counter() - t) * 1000.0 / len(frames))
    return float(np.median(per_frame)), float(np.percentile(per_frame, 90))


def quality(data_root: Path, out_json: Path | None) -> None:
    from liverfsm.vision.dataset import (
        MANIFEST_NAME,
        acquisition_heldout_params,
        default_heldout_params,
        read_manifest,
    )
    from liverfsm.drivers.sim.collect import collect
    from liverfsm.vision.train import EvalReport, evaluate

    torch.set_num_threads(2)
    sys.stdout.reconfigure(line_buffering=True)  # type: ignore[attr-defined]  # progress on a pipe
    sets = {"grid": default_heldout_params(), "acquire": acquisition_heldout_params()}
    reports: list[EvalReport] = []
    for set_name, params in sets.items():
        d = data_root / set_name
        if not (d / MANIFEST_NAME).is_file():
            collect(d, params)
        man = read_manifest(d)
        print(f"\nheld-out '{set_name}': seeds {man.params.seeds}, profile {man.params.profiles}, "
              f"{len(man.params.placements)} placements, {man.n_frames} frames, manifest {man.hash}")
        print(f"{'model':<7}{'segmenter':<16}{'lcc':>4}{'P':>7}{'R':>7}{'Dice':>7}  {'mean P':>7}{'mean R':>7}{'mean D':>7}{'portal FP':>10}")
        for model in ("full", "branch"):
            cands: list[tuple[str, Segmenter]] = [("classical", ClassicalSegmenter(largest_only=model == "branch"))]
            if package_weights_exist(model):
                cands.insert(0, (f"unet-{model}", UNetSegmenter.from_package(model)))
            for name, seg in cands:
                for r in evaluate(seg, d, model, name):
                    reports.append(r)
                    lcc = r.largest_component
                    print(f"{model:<7}{name:<16}{'y' if lcc else 'n':>4}{r.pooled.precision:>7.3f}{r.pooled.recall:>7.3f}"
                          f"{r.pooled.dice:>7.3f}  {r.mean_precision:>7.3f}{r.mean_recall:>7.3f}{r.mean_dice:>7.3f}"
                          f"{r.portal_fp_fraction:>10.4f}")
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text("[\n" + ",\n".join(r.model_dump_json() for r in reports) + "\n]\n")
        print(f"\nwrote {out_json}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--rows", type=int, default=300)
    ap.add_argument("--cols", type=int, default=160)
    ap.add_argument("--quality", action="store_true", help="held-out quality instead of speed")
    ap.add_argument("--data", type=Path, default=Path("data/segmentation-heldout"))
    ap.add_argument("--out", type=Path, default=None, help="JSON file for the quality reports")
    args = ap.parse_args()
    if args.quality:
        quality(args.data, args.out)
        return
    rng = np.random.default_rng(0)
    segmenters: dict[str, Segmenter] = {"classical": ClassicalSegmenter()}
    for name in ("full", "branch"):
        if package_weights_exist(name):
            segmenters[f"unet-{name}"] = UNetSegmenter.from_package(name)
    print(f"frame {args.rows} x {args.cols}, {args.repeats} repeats; ms per frame")
    print(f"{'segmenter':<14}{'threads':>8}{'batch':>6}{'median':>9}{'p90':>9}")
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for batch in (1, 16):
            frames = rng.integers(0, 255, (batch, args.rows, args.cols), dtype=np.uint8)
            for name, seg in segmenters.items():
                if name == "classical" and threads == 2:
                    continue  # classical does not use torch threads
                med, p90 = time_per_frame(seg, frames, args.repeats if batch == 1 else max(5, args.repeats // 4))
                print(f"{name:<14}{threads:>8}{batch:>6}{med:>9.2f}{p90:>9.2f}")
    torch.set_num_threads(1)
    frames = rng.integers(0, 255, (1, args.rows, args.cols), dtype=np.uint8)
    for name, seg in segmenters.items():
        if name.startswith("unet"):
            med, p90 = time_per_frame(seg, frames, args.repeats, post_lcc=True)
            print(f"{name + '+lcc':<14}{1:>8}{1:>6}{med:>9.2f}{p90:>9.2f}")


if __name__ == "__main__":
    main()
