"""Centralize: move left-right until the branching point sits under the transducer centre
(paper Algorithm 2, lines 12-20).

The paper steps a fixed d towards the mask's centre until it is within epsilon_1 px of the
image centre (20 px at 0.18 mm: 7 px at 0.5 mm); with ``rule: proportional`` the step is the
measured offset itself (capped at d), which settles in one or two moves instead of hunting.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from liverfsm.context import Context
from liverfsm.drivers.base import Rig
from liverfsm.plugin import State, StateParams
from liverfsm.states.motion import BodyMoves, MotionParams, column_direction, mask_centre_col, probe_position, settled_frame
from liverfsm.states.recording import liver_recording
from liverfsm.vision.segment import largest_component, make_segmenter, segment_frame


class CentralizeParams(StateParams):
    tolerance_px: float = Field(7.0, gt=0, description="epsilon_1: centre offset that counts as centred (paper 20 px at 0.18 mm)")
    step_mm: float = Field(5.0, gt=0, le=20, description="d: the paper's fixed step, and the cap of a proportional step")
    rule: Literal["fixed", "proportional"] = Field("proportional", description="fixed: always d (paper); proportional: the offset, capped at d")
    max_iterations: int = Field(20, ge=1, le=100, description="give up after this many moves (paper code: 20)")
    lost_area_px: int = Field(100, ge=1, description="a mask smaller than this means the HV is lost")
    segmenter: Literal["unet", "classical"] = Field("unet")
    motion: MotionParams = Field(default_factory=MotionParams)


class Centralize(State[CentralizeParams]):
    """Feedback moves along the image's lateral axis until the HV mask is centred."""

    requires = ("rig",)
    outcomes = ("centred", "lost")
    reads = ("hv_hit", "body_surface")
    writes = ("p_branch",)
    description = "centre the branching point in the image (Algorithm 2, lines 12-20)"

    def run(self, ctx: Context) -> str:
        p: CentralizeParams = self.params
        rig = ctx.require(Rig)
        rec = liver_recording(ctx)
        segmenter = make_segmenter(p.segmenter, "branch")
        moves = BodyMoves(ctx, p.motion)
        for i in range(p.max_iterations + 1):
            frame = settled_frame(rig, p.motion)
            mask = largest_component(segment_frame(segmenter, frame))
            centre = mask_centre_col(mask)
            rec.us_frame(frame, mask)
            if centre is None or int(mask.sum()) < p.lost_area_px:
                ctx.log(f"HV lost after {i} moves (area {int(mask.sum())} px)", level="WARN")
                return "lost"
            offset_px = centre - (frame.image.shape[1] - 1) / 2.0
            rec.centring(offset_px, p.tolerance_px)
            if abs(offset_px) <= p.tolerance_px:
                ctx.set("p_branch", probe_position(rig))
                ctx.log(f"centred after {i} moves (offset {offset_px:+.1f} px)")
                return "centred"
            if i == p.max_iterations:
                break
            offset_mm = offset_px * frame.spacing_mm[1]
            step = p.step_mm if p.rule == "fixed" else min(p.step_mm, abs(offset_mm))
            target = probe_position(rig) + np.sign(offset_mm) * step * column_direction(frame)
            moves.to(target[0], target[1])
        ctx.log(f"not centred within {p.max_iterations} moves", level="WARN")
        return "lost"
