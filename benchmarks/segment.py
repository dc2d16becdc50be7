"""Inference speed of the HV segmenters: median and p90 ms per frame, batch 1 and 16, torch threads 1 and 2.

Run: .venv/bin/python benchmarks/segment.py [--repeats N]
The target (issue 4) is a median of at most 10 ms per frame at the default input size.
Frames are synthetic speckle at the default 300 x 160 frame size (speed does not depend on content).
"""

from __future__ import annotations

import argparse
import time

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--rows", type=int, default=300)
    ap.add_argument("--cols", type=int, default=160)
    args = ap.parse_args()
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
