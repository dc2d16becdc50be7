"""AutoLabel: weak labels for a GridScan's frames once the CT is registered (issue 16's
collect-label-train loop; :mod:`liverfsm.vision.autolabel` says how and what the confidence is).

Every frame of the grid dataset gets the CT's HV annotation resampled on its plane under
``T_base_from_ct`` as its full-vessel and branching-point labels, and a per-frame confidence;
the shards are rewritten with ``labels: auto``. Each labelled frame goes to the recording
(the frame, its label as the mask, the confidence as a plot) for review in rerun before
training. The state reports its summary (``auto_labels``); on the sim the twin's truth observer
adds the labels' overlap with the truth to it (drivers/sim/truth_observer.py).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.drivers.base import UsFrame
from liverfsm.plugin import State, StateParams
from liverfsm.states.recording import liver_recording
from liverfsm.vision.autolabel import AutoLabelParams, auto_label
from liverfsm.vision.dataset import read_manifest
from liverfsm.vision.rig_dataset import load_shard, relabel_shard


class AutoLabelStateParams(StateParams):
    label: AutoLabelParams = Field(default_factory=AutoLabelParams)


class AutoLabelSummary(BaseModel):
    frames: int
    mean_confidence: float
    frames_with_vessel: int
    registration_quality: float


class AutoLabel(State[AutoLabelStateParams]):
    """Label the grid dataset's frames from the registered CT; a confidence per frame."""

    outcomes = ("done",)
    reads = ("grid_dataset", "T_base_from_ct", "hv_label")
    writes = ("auto_labels",)
    description = "weak labels for the grid's frames from the registered CT's HV annotation"

    def run(self, ctx: Context) -> str:
        p: AutoLabelStateParams = self.params
        rec = liver_recording(ctx)
        folder = ctx.get("grid_dataset")
        T_base_from_ct = np.asarray(ctx.get("T_base_from_ct"), dtype=float)
        hv = ctx.get("hv_label")
        registration = ctx.get("registration", None)
        quality = float(getattr(registration, "quality", 1.0))
        manifest = read_manifest(folder)
        shape = (manifest.frame_rows, manifest.frame_cols)
        spacing = manifest.pixel_spacing_mm
        confs: list[float] = []
        n_vessel = 0
        for shard in manifest.shards:
            ctx.check()
            arrays = load_shard(folder, shard)
            poses = list(arrays["T_base_from_probe"])
            full, branch, conf = auto_label(hv, T_base_from_ct, poses, shape, spacing, quality, p.label)
            relabel_shard(folder, shard, full, branch, conf, "auto")
            for image, T, t, force, mask, c in zip(arrays["images"], poses, arrays["times_s"], arrays["forces_n"], full, conf):
                rec.us_frame(UsFrame(image=image, spacing_mm=spacing, t_s=float(t), T_base_from_probe=T, force_n=float(force)), mask)
                rec.label_confidence(float(c))
            confs.extend(conf.tolist())
            n_vessel += int(full.reshape(len(full), -1).any(axis=1).sum())
        summary = AutoLabelSummary(
            frames=len(confs),
            mean_confidence=float(np.mean(confs)) if confs else 0.0,
            frames_with_vessel=n_vessel,
            registration_quality=quality,
        )
        ctx.set("auto_labels", ctx.report("auto_labels", summary))
        ctx.log(f"auto-labelled {summary.frames} frames ({n_vessel} with vessel), mean confidence {summary.mean_confidence:.2f}")
        return "done"
