"""The methods compared side by side, as mission overrides on one shared trial.

A method is a registration (which Register runs) plus SliceMatch overrides. Every method
runs on the same checkpointed prefix of a trial (Contact..Acquire), so the methods differ in
nothing but what they are.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

# Register variants: the state Register runs as, by overrides of the liver mission
REGISTRATIONS: dict[str, list[str]] = {
    # the project's measured best (the mission as is)
    "best": [],
    # the authors' registration (Mattes MI, 30 steps, centroid start); they had no quality gate
    "paper": ["states.Register.params.method=paper", "states.Register.params.min_quality=0"],
    # the RGB-D body surface registered to the CT skin, no vessels; like the authors', without
    # its quality gate: the evaluation scores where each registration would image (the mission
    # as it ships keeps the gate, which stopped every `hard` trial at a fit 12-14 mm off)
    "surface": ["states.Register.plugin=surface_register", "states.Register.params.min_quality=0"],
}

# SliceMatch that keeps the registration's estimate: one frame at g_hat, r = g_hat
NO_SLICE_MATCH = ["states.SliceMatch.params.mode=single", "states.SliceMatch.params.n_waypoints=1", "states.SliceMatch.params.search_mm=0"]


class Method(BaseModel):
    """One way of running the target-imaging part of the pipeline."""

    model_config = ConfigDict(frozen=True)

    name: str
    registration: str = Field(description="key of REGISTRATIONS")
    slice_match: list[str] = Field(default_factory=list, description="--set overrides of the target-imaging run (SliceMatch, SlipCheck)")
    description: str


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            name="paper",
            registration="paper",
            slice_match=[
                "states.SliceMatch.params.mode=single",
                "states.SliceMatch.params.n_waypoints=21",
                "states.SliceMatch.params.reference=axial",
                "states.SliceMatch.params.score=omia",
                "states.SliceMatch.params.max_shift_mm=null",
                "states.SlipCheck.params.enabled=false",
            ],
            description="the published method: the authors' registration, the CT axial slice, raw OMIA",
        ),
        Method(name="default", registration="best", description="the project's mission as it ships"),
        Method(name="no_slice_match", registration="best", slice_match=NO_SLICE_MATCH, description="the registration's estimate alone"),
        Method(
            name="surface", registration="surface", slice_match=[*NO_SLICE_MATCH, "states.SlipCheck.params.enabled=false"],
            description="RGB-D body surface to CT skin (ICP), no vessels, no slice match, no slip check",
        ),
    )
}
DEFAULT_METHODS: tuple[str, ...] = ("paper", "default", "no_slice_match", "surface")


def registrations_for(methods: list[str]) -> list[str]:
    """The Register variants the methods need, each run once per trial."""
    out: list[str] = []
    for name in methods:
        reg = METHODS[name].registration
        if reg not in out:
            out.append(reg)
    return out
