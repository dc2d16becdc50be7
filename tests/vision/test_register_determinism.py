"""The paper's registration (SimpleITK, Mattes MI) gives the same transform bit for bit on every run.

ITK 5.4's Mattes metric merges its threads' sums in the order they finish (liverfsm/vision/
register_intensity.py); the registration runs on ``RegistrationSettings.itk_threads`` threads (1)
and leaves ITK's process-wide default as it found it.
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk

from liverfsm.vision.register import paper_settings, register
from liverfsm.vision.register_intensity import itk_global_threads


def _vessels(shift_mm: tuple[float, float, float]) -> sitk.Image:
    """Three balls and a bar at 1 mm, moved by ``shift_mm``: a small vessel mask."""
    n = 56
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(float)
    s = np.asarray(shift_mm)
    arr = np.zeros((n, n, n), np.uint8)
    for (cx, cy, cz), r in (((28, 28, 28), 9.0), ((18, 38, 26), 5.0), ((38, 16, 33), 6.0)):
        arr[(x - cx - s[0]) ** 2 + (y - cy - s[1]) ** 2 + (z - cz - s[2]) ** 2 < r * r] = 1
    arr[(abs(x - 28 - s[0]) < 2) & (abs(y - 28 - s[1]) < 20) & (abs(z - 28 - s[2]) < 1)] = 1
    img = sitk.GetImageFromArray(arr)
    img.SetOrigin((-28.0, -28.0, -28.0))
    return img


def test_paper_registration_is_bit_identical_run_to_run_and_restores_itk_threads() -> None:
    h_us, h_ct = _vessels((2.0, -1.0, 1.0)), _vessels((0.0, 0.0, 0.0))
    s = paper_settings().model_copy(update={"crop_size": 48})
    before = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(max(2, before))  # several threads around it, even on one core
    try:
        runs = [register(h_us, h_ct, s) for _ in range(3)]
        assert sitk.ProcessObject.GetGlobalDefaultNumberOfThreads() == max(2, before)
    finally:
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(before)
    first = np.asarray(runs[0].T_base_from_ct)
    for r in runs[1:]:
        assert np.array_equal(np.asarray(r.T_base_from_ct), first)  # bit for bit, not allclose
        assert r.metric_value == runs[0].metric_value and r.iterations == runs[0].iterations
    # and it is a registration: the optimiser ran and ended near H_US's offset (2, -1, 1) mm from the CT
    # (the paper's 30 steps on binary masks this small are coarse: 1.3 mm off, measured)
    assert 1 <= runs[0].iterations <= 30
    assert np.linalg.norm(first[:3, 3] - (2.0, -1.0, 1.0)) < 2.5

def test_itk_global_threads_sets_and_restores_even_on_error() -> None:
    before = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
    with itk_global_threads(1):
        assert sitk.ProcessObject.GetGlobalDefaultNumberOfThreads() == 1
        with itk_global_threads(None):  # None: leave it
            assert sitk.ProcessObject.GetGlobalDefaultNumberOfThreads() == 1
    assert sitk.ProcessObject.GetGlobalDefaultNumberOfThreads() == before
    try:
        with itk_global_threads(1):
            raise KeyError("inside")
    except KeyError:
        pass
    assert sitk.ProcessObject.GetGlobalDefaultNumberOfThreads() == before
