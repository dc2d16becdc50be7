"""The paper's own figures, measured on a physical phantom (CIRS 057A) with a UR5e.

Printed beside the twin's in every table, always labelled as the physical bench's.
"""

from __future__ import annotations

# Table "Success Rates at Different Scan Ranges" (5 trials x 100 targets), percent
SUCCESS_EPS_MM: tuple[float, ...] = (1.0, 3.0, 5.0, 9.0)
SUCCESS_AVG = {1.0: 44.8, 3.0: 70.6, 5.0: 84.8, 9.0: 89.8}
SUCCESS_HIGH = {1.0: 56.0, 3.0: 86.0, 5.0: 94.0, 9.0: 97.0}
SUCCESS_LOW = {1.0: 20.0, 3.0: 63.0, 5.0: 75.0, 9.0: 82.0}

# Table "Coordinate Mapping Statistics" (10 trials), mean 3D overlap of the HV volumes
REGISTRATION_BEFORE = {"precision": 0.37, "recall": 0.24, "dice": 0.29}
REGISTRATION_AFTER = {"precision": 0.63, "recall": 0.40, "dice": 0.49}

# Segmentation (Fig. "Vessel segmentation performance over 10 trials"): the text gives only
# "an average score above 0.85 across all performance metrics" for the branching-point model
SEGMENTATION_BRANCH_ABOVE = 0.85

LABEL = "measured on a physical phantom (CIRS 057A) by the paper's authors"
