"""The twin's difficulty profile names: a light module (no numpy), so the command line can
offer ``--profile`` choices without importing the twin. The profiles' values are the table in
:mod:`liverfsm.drivers.sim.profiles`, keyed by these names."""

from __future__ import annotations

from typing import Literal, get_args

ProfileName = Literal["ideal", "bench", "bench_cl", "hard"]
PROFILE_NAMES: tuple[str, ...] = get_args(ProfileName)
DEFAULT_PROFILE: ProfileName = "bench"
