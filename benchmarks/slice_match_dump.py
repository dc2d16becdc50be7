"""A benchmark harness, not a production state: SliceMatch that also saves each sweep with the truth.

Used through the evaluation, whose mission it joins by a plugin reference (the module must be
importable, hence ``PYTHONPATH=benchmarks``)::

    SM_DUMP_DIR=logs/smdump/hard PYTHONPATH=benchmarks liverfsm eval --profile hard --seed 6200 \\
        --target-trials 5 --targets 20 --experiments targets --methods default --workers 1 --no-plots \\
        --set states.SliceMatch.plugin=slice_match_dump:SliceMatchDump --out logs/smh-hard

Per trial it writes ``SM_DUMP_DIR/<p_branch x>_<y>.npz``: for each sweep ``s<i>_xs`` (waypoints,
mm), ``s<i>_us`` (the full-vessel masks), ``s<i>_truth`` (the twin's true full-vessel masks of
the same frames), ``s<i>_planes`` (the CT planes the sweep is compared with: offsets -K..K beyond
the sweep), ``s<i>_spacing_mm`` (the frames' pixel spacing) and ``s<i>_true_offset`` (mm: the registration's error along x at the sweep's
targets, g_hat_x minus where the calibrated probe images them). It reads the twin's truth,
which no production state may; ``benchmarks/slice_match_recovery.py`` scores the saved sweeps.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from liverfsm.context import Context
from liverfsm.drivers.base import Rig
from liverfsm.geometry import apply
from liverfsm.states.motion import BodyMoves
from liverfsm.states.slice_match import SliceMatch, sweep_ct_planes


class SliceMatchDump(SliceMatch):
    """SliceMatch, plus each sweep's masks, the truth's masks, its CT planes and its true x error."""

    def run(self, ctx: Context) -> str:
        self._sweeps: list[tuple[list[float], list[Any], list[np.ndarray], list[np.ndarray]]] = []
        self._truth: dict[float, np.ndarray] = {}
        outcome = super().run(ctx)
        if self.params.n_waypoints > 1:
            self._save(ctx)
        return outcome

    def _shoot(self, ctx: Context, moves: BodyMoves, segmenter: Any, xs: list[float], y_mm: float) -> tuple[list, list]:
        frames, masks = super()._shoot(ctx, moves, segmenter, xs, y_mm)
        self._sweeps.append((list(xs), frames, masks, [self._truth[round(x, 3)] for x in xs]))
        return frames, masks

    def _shoot_one(self, ctx: Context, moves: BodyMoves, segmenter: Any, x_mm: float, y_mm: float) -> tuple[Any, Any]:
        rig = ctx.require(Rig)
        if rig.truth is None:
            raise RuntimeError("slice_match_dump needs the twin's truth (the sim backend)")
        shot = super()._shoot_one(ctx, moves, segmenter, x_mm, y_mm)
        self._truth[round(x_mm, 3)] = rig.truth.hv_masks(25.0)[0]
        return shot

    def _save(self, ctx: Context) -> None:
        rig = ctx.require(Rig)
        T = np.asarray(ctx.get("T_base_from_ct"), dtype=float)
        label = ctx.get("hv_label")
        p_branch = np.asarray(ctx.get("p_branch"), dtype=float)
        targets = np.asarray(ctx.get("targets"), dtype=float).reshape(-1, 3)
        g_hat = apply(T, targets)
        out: dict[str, np.ndarray] = {"T_base_from_ct": T, "p_branch": p_branch}
        for i, (xs, frames, masks, truth) in enumerate(self._sweeps):
            planes = sweep_ct_planes(self.params, label, T, np.asarray(xs), p_branch, frames)
            near = np.abs(g_hat[:, 0] - 0.5 * (xs[0] + xs[-1])) < 1.5
            seen = rig.truth.seen_by_probe(rig.truth.ct_to_base(targets[near])) if near.any() else np.empty((0, 3))
            out[f"s{i}_xs"] = np.asarray(xs)
            out[f"s{i}_us"] = np.stack(masks)
            out[f"s{i}_truth"] = np.stack(truth)
            out[f"s{i}_planes"] = planes
            out[f"s{i}_spacing_mm"] = np.asarray(frames[0].spacing_mm)
            out[f"s{i}_true_offset"] = np.asarray(float(np.mean(g_hat[near, 0] - seen[:, 0])) if near.any() else np.nan)
        folder = os.environ.get("SM_DUMP_DIR", "logs/smdump")
        os.makedirs(folder, exist_ok=True)
        np.savez_compressed(os.path.join(folder, f"{p_branch[0]:.2f}_{p_branch[1]:.2f}.npz"), **out)
