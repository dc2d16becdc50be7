"""Acquire that also keeps the twin's ground-truth labels of every frame it keeps.

The segmentation experiment needs, for each of the 64 acquired frames, the truth at the very
pose the frame was taken from. This state runs the mission's Acquire unchanged and listens to
its probe: after each frame it asks the sim for the label image at the same true pose and
force (rendering is a pure function of pose and force, so this changes nothing the state
sees). It is used only by the evaluation, as ``plugin: liverfsm.eval.labelled_acquire:LabelledAcquire``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from liverfsm.context import Context
from liverfsm.drivers.base import Rig
from liverfsm.geometry import invert
from liverfsm.states.acquire import Acquire
from liverfsm.vision.dataset import BRANCH_LABELS, HV_LABELS, branch_mask

BRANCH_RADIUS_MM = 25.0  # as the training data's branching-point masks (dataset.CollectParams)


class _LabellingProbe:
    """Wraps the sim probe: every frame handed out is paired with its truth masks."""

    def __init__(self, probe: Any, world: Any, arm: Any) -> None:
        self._probe = probe
        self._world = world
        self._arm = arm
        self.records: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def frame(self, newer_than_s: float | None = None) -> Any:
        frame = self._probe.frame(newer_than_s)
        labels = self._probe.label_image()
        T = invert(self._world.T_base_from_phantom) @ self._arm.true_probe_pose()
        pts = self._probe.us.pixel_points_phantom_mm(T, self._arm.contact_force_n())
        full = np.isin(labels, HV_LABELS)
        branch = branch_mask(labels, pts, self._world.phantom.confluence_mm, BRANCH_LABELS, BRANCH_RADIUS_MM)
        self.records.append((frame.image, full, branch))
        return frame

    def __getattr__(self, name: str) -> Any:
        return getattr(self._probe, name)


class LabelledAcquire(Acquire):
    """The mission's Acquire, plus ``acquired_labels_full`` / ``acquired_labels_branch`` on the sim."""

    writes = (*Acquire.writes, "acquired_labels_full", "acquired_labels_branch")
    description = "Acquire, keeping the sim's truth masks of the kept frames (evaluation only)"

    def run(self, ctx: Context) -> str:
        rig = ctx.require(Rig)
        arm = getattr(rig.robot, "arm", None)
        if rig.truth is None or arm is None:
            return super().run(ctx)
        listener = _LabellingProbe(rig.probe, rig.truth, arm)
        probe = rig.probe
        rig.probe = listener
        try:
            outcome = super().run(ctx)
        finally:
            rig.probe = probe
        if "acquired_frames" in ctx:
            full, branch = _match(ctx.get("acquired_frames"), listener.records)
            ctx.set("acquired_labels_full", full)
            ctx.set("acquired_labels_branch", branch)
        return outcome


def _match(kept: np.ndarray, records: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The truth of each kept frame, found in the order the frames were taken."""
    full, branch = [], []
    j = 0
    for image, f, b in records:
        if j < len(kept) and np.array_equal(image, kept[j]):
            full.append(f)
            branch.append(b)
            j += 1
    if j != len(kept):
        raise RuntimeError(f"matched {j} of {len(kept)} acquired frames to their labels")
    return np.stack(full), np.stack(branch)
