"""The twin's :class:`~liverfsm.drivers.base.Truth`: its world and the probe's real pose, for observers.

One object answers everything an observer scores a run against: where the CT's anatomy
really lies (the world, with every slip so far), where the probe really is (the arm the
probe renders from: the sim arm, or on a hardware-in-the-loop run the twin's view of the
real arm), and what the probe's plane really shows (the labels rendered at that pose). No
state sees it (liverfsm/observe.py); the rig carries it as ``rig.truth``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from liverfsm.drivers.sim.world import SimWorld
from liverfsm.geometry import invert

if TYPE_CHECKING:
    from liverfsm.drivers.sim.backend import SimProbe


class TwinTruth:
    """The :class:`~liverfsm.drivers.base.Truth` of one twin: ``world`` and the probe that renders it."""

    def __init__(self, world: SimWorld, probe: "SimProbe", label_acquisitions: bool = False) -> None:
        self.world = world
        self.probe = probe
        self._label_acquisitions = bool(label_acquisitions)

    @property
    def label_acquisitions(self) -> bool:
        return self._label_acquisitions

    @property
    def T_base_from_ct(self) -> np.ndarray:
        return self.world.T_base_from_ct

    @property
    def table_z_mm(self) -> float:
        return float(self.world.table_z_mm)

    def _world_at(self, at_s: float | None) -> SimWorld:
        """The world as it lay at mission time ``at_s`` (the slips up to then); now when None."""
        if at_s is None or self.world.motion.is_static:
            return self.world
        t = float(at_s)
        return dataclasses.replace(self.world, now=lambda: t)

    def ct_to_base(self, points_ct: np.ndarray, at_s: float | None = None) -> np.ndarray:
        return self._world_at(at_s).ct_to_base(points_ct)

    def seen_by_probe(self, points_base: np.ndarray, at_s: float | None = None) -> np.ndarray:
        return self._world_at(at_s).seen_by_probe(points_base)

    def T_seen_from_true(self, at_base: np.ndarray) -> np.ndarray:
        return self.world.T_seen_from_true(at_base)

    def surface_z_mm(self, x_mm: float, y_mm: float) -> float:
        return float(self.world.surface_z_mm(x_mm, y_mm))

    def true_probe_pose(self) -> np.ndarray:
        return np.asarray(self.probe.arm.true_probe_pose(), dtype=float)

    def label_image(self) -> np.ndarray:
        return self.probe.label_image()

    def hv_masks(self, branch_radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """Full-vessel and branching-point masks of the plane at the probe's true pose and force."""
        from liverfsm.vision.dataset import BRANCH_LABELS, HV_LABELS, branch_mask

        labels = self.probe.label_image()
        arm = self.probe.arm
        T_phantom_from_probe = invert(self.world.T_base_from_phantom) @ arm.true_probe_pose()
        points = self.probe.us.pixel_points_phantom_mm(T_phantom_from_probe, arm.contact_force_n())
        full = np.isin(labels, HV_LABELS)
        branch = branch_mask(labels, points, self.world.phantom.confluence_mm, BRANCH_LABELS, branch_radius_mm)
        return full, branch
