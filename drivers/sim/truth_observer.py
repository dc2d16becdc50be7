"""The twin's evaluation observer: scores a run against the truth, beside the states, never in them.

Registered as ``twin_truth`` in the entry-point group ``liverfsm.observers``; it takes part in
every run whose rig has a :class:`~liverfsm.drivers.base.Truth` (the sim, and a
hardware-in-the-loop run whose body is the twin's). What it adds to the run directory:

- summary.json ``registration``: the TRE (``tre_mm``), the error against where the calibrated
  probe sees the targets (``tre_probe_mm``), the calibration error, and for a vessel
  registration the overlap under the mapping the probe's images really obey (``at_truth``);
- summary.json ``targets``: per target its true position at the time the state turned to it,
  the estimate's errors, per frame the true distance of the image plane from the target
  (``true_plane_distance_mm``), the best of them and ``found`` (an image plane within
  :data:`~liverfsm.drivers.sim.scores.FOUND_WITHIN_MM` of the target, the target in view: the paper's success criterion);
- summary.json ``retract``: the true tip and its clearance above the body (or the table);
- ``truth/<state>.npz`` for an Acquire state when the twin keeps acquisition masks (the
  segmentation experiment): the full-vessel and branching-point masks of each kept frame;
- a GridScan's shards: the truth label of each frame (``truth_labels``), and AutoLabel's summary: its
  labels' overlap with them.

Each frame's truth is taken when the probe delivers it (the frame tap); a target's true
position is the truth of the moment the state turned to it (``TargetResult.started_s``). The
models and the scoring are :mod:`liverfsm.drivers.sim.scores`; this module stays light to
import (every run loads it, to ask whether its rig has a truth) and imports them only then.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from liverfsm.context import Context
from liverfsm.drivers.base import Rig, Truth
from liverfsm.observe import Observer, StateVisit

BRANCH_RADIUS_MM = 25.0  # as the training data's branching-point masks (dataset.CollectParams)


class TruthObserver(Observer):
    """Adds the twin's truth to what the states report (see the module's docstring)."""

    wants_frames = True

    def __init__(self, truth: Truth) -> None:
        self.truth = truth
        self._masking = False  # the visit is an acquisition whose frames' masks are kept
        self._labelling = False  # the visit is a grid scan whose frames' labels are kept
        self._frames: dict[float, Any] = {}  # capture time -> FrameTruth
        self._masks: dict[float, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._labels: dict[float, np.ndarray] = {}

    @classmethod
    def attach(cls, resources: Any) -> "TruthObserver | None":
        if isinstance(resources, Rig) and resources.truth is not None:
            return cls(resources.truth)
        return None

    # -- hooks ------------------------------------------------------------------------------
    def state_entered(self, ctx: Context, visit: StateVisit) -> None:
        from liverfsm.states.acquire import Acquire  # the states' heavy imports only where a rig has a truth
        from liverfsm.states.grid_scan import GridScan

        plugin = visit.plugin if isinstance(visit.plugin, type) else type(None)
        self._masking = issubclass(plugin, Acquire) and self.truth.label_acquisitions
        self._labelling = issubclass(plugin, GridScan)
        self._frames, self._masks, self._labels = {}, {}, {}

    def frame(self, ctx: Context, frame: Any) -> None:
        from liverfsm.drivers.sim.scores import FrameTruth

        self._frames[frame.t_s] = FrameTruth(self.truth.true_probe_pose(), ctx.clock.now(), frame.image.shape, frame.spacing_mm, frame.fan)
        if self._masking:
            self._masks.setdefault(frame.t_s, []).append(self.truth.hv_masks(BRANCH_RADIUS_MM))
        if self._labelling:
            self._labels[frame.t_s] = self.truth.label_image()

    def report(self, ctx: Context, key: str, section: Any) -> Any:
        from liverfsm.drivers.sim.scores import FOUND_WITHIN_MM, score_auto_labels, score_registration, score_retract, score_target
        from liverfsm.states.auto_label import AutoLabelSummary
        from liverfsm.states.image import TargetResult
        from liverfsm.states.recording import liver_recording
        from liverfsm.states.register import RegistrationReport
        from liverfsm.states.safe_retract import RetractReport
        from liverfsm.vision.register import RegistrationResult

        if key == "registration" and isinstance(section, RegistrationReport):
            result = ctx.get("registration", None)
            vessels = isinstance(result, RegistrationResult) and "h_us" in ctx and "hv_label" in ctx
            targets = np.asarray(ctx.get("targets"), dtype=float) if "targets" in ctx else None
            scored = score_registration(
                self.truth, section, result, targets, ctx.get("h_us") if vessels else None, ctx.get("hv_label") if vessels else None
            )
            if targets is not None and result is not None:
                liver_recording(ctx).true_targets(self.truth.ct_to_base(targets))
            return scored
        if key == "targets" and isinstance(section, list) and all(isinstance(t, TargetResult) for t in section):
            scored_targets = [score_target(self.truth, t, [self._frames[t_s] for t_s in t.frame_t_s]) for t in section]
            if scored_targets:
                ctx.log(f"targets found within {FOUND_WITHIN_MM} mm: {sum(bool(t.found) for t in scored_targets)} of {len(scored_targets)}")
            return scored_targets
        if key == "retract" and isinstance(section, RetractReport) and section.arm_reachable:
            return score_retract(self.truth, section)
        if key == "auto_labels" and isinstance(section, AutoLabelSummary) and "grid_dataset" in ctx:
            scored_labels = score_auto_labels(section, ctx.get("grid_dataset"))
            if scored_labels.truth is not None:
                ctx.log(f"auto-labels against the truth: Dice {scored_labels.truth.dice:.3f}")
            return scored_labels
        return section

    def state_exited(self, ctx: Context, visit: StateVisit) -> None:
        if self._masking and "acquisition" in ctx and ctx.recorder is not None:
            self._write_acquisition_masks(ctx.recorder.run_dir / "truth" / f"{visit.name}.npz", ctx.get("acquisition").frame_t_s)
        if self._labelling and "grid_dataset" in ctx:
            from liverfsm.vision.rig_dataset import add_truth_labels

            add_truth_labels(ctx.get("grid_dataset"), self._labels)
        self._masking = self._labelling = False
        self._frames, self._masks, self._labels = {}, {}, {}

    # -- per-frame truth files --------------------------------------------------------------
    def _write_acquisition_masks(self, path: Path, kept_t_s: list[float]) -> None:
        """The masks of each kept frame, in the acquisition's order (its frames' capture times)."""
        full: list[np.ndarray] = []
        branch: list[np.ndarray] = []
        for t_s in kept_t_s:
            taken = self._masks.get(t_s)
            if not taken:
                raise RuntimeError(f"matched {len(full)} of {len(kept_t_s)} acquired frames to their masks")
            f, b = taken.pop(0)
            full.append(f)
            branch.append(b)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, full=np.stack(full), branch=np.stack(branch), t_s=np.asarray(kept_t_s, dtype=float))
