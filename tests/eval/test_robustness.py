"""The robustness experiment: starts, the table, and `best` from 20 mm / 20 degree starts on a small tree."""

from __future__ import annotations

import numpy as np
import pytest

from liverfsm.eval.robustness import Acquisition, cells, elastix_available, perturbed_start, robustness_markdown, run_starts
from liverfsm.eval.robustness import RobustnessResults
from liverfsm.eval.runner import EvalConfig
from liverfsm.geometry import apply, centroid_mm, invert
from liverfsm.vision.volume import hv_volume_from_labels
from tests.vision.test_register import acquire, placement, rotation_error_deg, tree_label


@pytest.fixture(scope="module")
def acq() -> Acquisition:
    label, conf = tree_label(True)
    T_true, _ = placement(True, 5.0, (8.0, -10.0, 0.0))
    conf_base = apply(T_true, conf)
    h_us = acquire(label, T_true, np.array([conf_base[0] + 2.0, conf_base[1], 100.0]))
    targets = conf + np.random.default_rng(0).uniform(-25, 25, size=(30, 3))
    true_mm = apply(T_true, targets)
    return Acquisition(seed=0, h_us=h_us, hv_ct=hv_volume_from_labels(label), targets_ct_mm=targets, true_mm=true_mm,
                       seen_mm=true_mm, T_base_from_ct_true=T_true, g_us_mm=centroid_mm(h_us))


def test_a_start_is_the_truth_moved_by_the_offset_and_turned_by_the_yaw(acq: Acquisition) -> None:
    T = invert(perturbed_start(acq, 20.0, 90.0, 0.0))
    assert np.allclose(apply(T, acq.targets_ct_mm) - acq.true_mm, [0.0, 20.0, 0.0])
    T = invert(perturbed_start(acq, 0.0, 0.0, -20.0))
    assert rotation_error_deg(T, acq.T_base_from_ct_true) == pytest.approx(20.0)
    g_ct = apply(invert(acq.T_base_from_ct_true), acq.g_us_mm)
    assert np.allclose(apply(T, g_ct), acq.g_us_mm)  # turned about the US centroid


def test_best_succeeds_from_20_mm_and_20_degree_starts(acq: Acquisition) -> None:
    rows = run_starts([acq], ["best"], directions=2)
    assert len(rows) == 3 * (1 + 3 * 2)  # yaw x (offset 0 once, then offsets x directions)
    assert sum(not r.shared for r in rows) == 5  # best runs once per signed yaw: an offset cannot reach it
    table = {(c.offset_mm, c.yaw_deg): c for c in cells(rows, 3.0)}
    assert table[(20.0, 20.0)].success_pct == 100.0 and table[(30.0, 20.0)].error_median_mm < 1.5
    md = robustness_markdown(RobustnessResults(seeds=[0], methods=["best"], success_mm=3.0, directions=2, cells=cells(rows, 3.0), starts=rows))
    assert "| best | 20 deg | 100% (" in md


@pytest.mark.slow
@pytest.mark.skipif(not elastix_available(), reason='itk-elastix not installed (pip install -e ".[peer]")')
def test_elastix_recovers_a_5_mm_start(acq: Acquisition) -> None:
    from liverfsm.vision.register_elastix import elastix_register

    start = perturbed_start(acq, 5.0, 30.0, 3.0)
    T = elastix_register(acq.h_us, acq.hv_ct, start).T_base_from_ct()
    assert np.median(np.linalg.norm(apply(T, acq.targets_ct_mm) - acq.true_mm, axis=1)) < 1.5
    assert np.median(np.linalg.norm(apply(invert(start), acq.targets_ct_mm) - acq.true_mm, axis=1)) > 4.0


def test_the_robustness_experiment_runs_the_prefix_of_every_trial() -> None:
    specs = EvalConfig(experiments=["robustness"], trials=3).specs()
    assert [s.seed for s in specs] == [0, 1, 2]
    assert not any(s.segmentation or s.registration or s.targets for s in specs)
    with pytest.raises(ValueError, match="robustness"):
        EvalConfig(experiments=["robustnes"])
