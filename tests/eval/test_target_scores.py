"""The evaluation's per-target scores read from a run: an unreached target (no image) is a miss, not a crash."""

from __future__ import annotations

import json
from pathlib import Path

from liverfsm.drivers.sim.scores import ScoredTarget
from liverfsm.eval.trial import _target_scores
from liverfsm.record import Summary


def scored(index: int, distances: list[float], in_view: list[bool], unreached: str = "") -> ScoredTarget:
    p = [400.0, 10.0 * index, 70.0]
    return ScoredTarget(index=index, ct_mm=p, estimate_mm=p, g_hat_mm=p, images=1, frame_t_s=[1.0] * len(distances), unreached=unreached,
                        true_plane_distance_mm=distances, true_in_view=in_view, plane_error_mm=0.2, error_mm=1.0,
                        registration_error_mm=1.0, registration_error_probe_mm=0.5, found=bool(distances) and distances[0] <= 0.5)


def test_an_unreached_target_scores_as_missed_beside_an_imaged_one(tmp_path: Path) -> None:
    for index, poses in ((0, [{"k": 0, "offset_mm": 0.0}]), (1, [])):
        folder = tmp_path / "images" / f"target_{index:03d}"
        folder.mkdir(parents=True)
        (folder / "poses.json").write_text(json.dumps(poses))
    targets = [scored(0, [0.3], [True]), scored(1, [], [], unreached="no contact within 25 mm below the mapped surface")]
    summary = Summary.model_validate({**Summary(mission="t").model_dump(mode="json"), "targets": [t.model_dump(mode="json") for t in targets]})
    out = _target_scores("default", tmp_path, summary, True, 2)
    imaged, missed = out.targets
    assert imaged.plane_distance_mm == 0.3 and imaged.inside is True
    assert missed.plane_distance_mm is None and missed.inside is False
    assert out.ok and out.success[0] == 0.5  # eps 0: one of the two targets (a fraction)
