"""report.md and the PNG plots of an evaluation, in the paper's layout.

The paper's figures stand beside the twin's in every table, always labelled as measured on a
physical phantom: the twin is a model of that bench, not the bench.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from liverfsm.eval import paper
from liverfsm.eval.aggregate import EvalResults, Spread
from liverfsm.eval.methods import METHODS
from liverfsm.eval.success import HEADLINE_EPS_MM
from liverfsm.drivers.sim.scores import FOUND_WITHIN_MM
from liverfsm.eval.trial import DETERMINISTIC, TIMEOUTS

REGISTRATION_LABEL = {"best": "best (default, no_slice_match)", "paper": "paper", "surface": "surface"}


def _f(v: float | None, fmt: str = "{:.2f}") -> str:
    return "n/a" if v is None or not np.isfinite(v) else fmt.format(v)


def _pct(s: Spread | None, which: str = "mean") -> str:
    if s is None:
        return "n/a"
    return _f(getattr(s, which), "{:.1f}%")


def headline_table(results: EvalResults) -> str:
    """Success at eps = 1/3/5/9 mm (mean over trials), TRE and plane error: one row per method."""
    eps = [f"{e:g}" for e in HEADLINE_EPS_MM]
    lines = [
        "| method | " + " | ".join(f"±{e} mm" for e in eps)
        + " | registration error, probe's frame: median / p90 (mm) | TRE incl. calibration error: median / p90 (mm) | plane error median / p90 (mm) |",
        "|---|" + "---|" * len(eps) + "---|---|---|",
        "| paper's own figures, " + "physical phantom | " + " | ".join(f"{paper.SUCCESS_AVG[float(e)]:.1f}%" for e in eps) + " | n/a | n/a | n/a |",
    ]
    for name, s in results.targets.items():
        lines.append(
            f"| {name} | " + " | ".join(_pct(s.headline.get(e)) for e in eps)
            + f" | {_f(s.tre_probe_median_mm)} / {_f(s.tre_probe_p90_mm)} | {_f(s.tre_median_mm)} / {_f(s.tre_p90_mm)}"
            + f" | {_f(s.plane_error_median_mm)} / {_f(s.plane_error_p90_mm)} |"
        )
    return "\n".join(lines)


def _success_tables(results: EvalResults) -> list[str]:
    eps = [f"{e:g}" for e in HEADLINE_EPS_MM]
    head = "| Scan range (eps) | " + " | ".join(f"±{e}mm" for e in eps) + " |\n|---|" + "---|" * len(eps)
    out = [
        f"**Paper** ({paper.LABEL}), 5 trials x 100 targets:\n",
        head,
        "| Avg. success rate | " + " | ".join(f"{paper.SUCCESS_AVG[float(e)]:.1f}%" for e in eps) + " |",
        "| Highest success rate | " + " | ".join(f"{paper.SUCCESS_HIGH[float(e)]:.1f}%" for e in eps) + " |",
        "| Lowest success rate | " + " | ".join(f"{paper.SUCCESS_LOW[float(e)]:.1f}%" for e in eps) + " |",
        "",
    ]
    for name, s in results.targets.items():
        out += [
            f"**{name}** (digital twin, `{results.profile}`, {s.trials} trials, {s.trials_completed} completed; "
            f"peak contact force during moves between points {_f(s.transfer_peak_force_n, '{:.1f}')} N; {METHODS[name].description}):\n",
            head,
            "| Avg. success rate | " + " | ".join(_pct(s.headline[e]) for e in eps) + " |",
            "| Highest success rate | " + " | ".join(_pct(s.headline[e], "max") for e in eps) + " |",
            "| Lowest success rate | " + " | ".join(_pct(s.headline[e], "min") for e in eps) + " |",
            "",
        ]
    return out


def _registration_table(results: EvalResults) -> list[str]:
    keys = ("precision", "recall", "dice")
    out = [
        "| registration | trials ok | 3D precision before -> after | 3D recall before -> after | 3D Dice before -> after "
        "| registration error, probe's frame: median / p90 (mm) | TRE incl. calibration error: median / p90 (mm) |",
        "|---|---|---|---|---|---|---|",
        f"| paper's own figures, physical phantom | 10 / 10 | "
        + " | ".join(f"{paper.REGISTRATION_BEFORE[k]:.2f} -> {paper.REGISTRATION_AFTER[k]:.2f}" for k in keys)
        + " | n/a | n/a |",
    ]
    for v, r in results.registration.items():
        out.append(
            f"| {REGISTRATION_LABEL.get(v, v)} | {r.trials_ok} / {r.trials} | "
            + " | ".join(f"{_f(r.before[k].mean, '{:.3f}')} -> {_f(r.after[k].mean, '{:.3f}')}" for k in keys)
            + f" | {_f(r.tre_probe_median_mm)} / {_f(r.tre_probe_p90_mm)} | {_f(r.tre_median_mm)} / {_f(r.tre_p90_mm)} |"
        )
    true = next((r for r in results.registration.values() if r.at_truth and r.at_truth["dice"].n), None)
    if true is not None:
        out.append(
            "| the true mapping (the twin's ceiling) | | " + " | ".join(f"{_f(true.at_truth[k].mean, '{:.3f}')}" for k in keys)
            + f" | 0 | {_f(true.calibration_error_median_mm)} / {_f(true.calibration_error_p90_mm)} (the calibration error) |"
        )
    return out


def _segmentation_table(results: EvalResults) -> list[str]:
    out = [
        "| model | segmenter | trials | frames | precision | recall | Dice |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in results.segmentation:
        out.append(
            f"| {s.model} | {s.kind} | {s.trials} | {s.frames} | {_f(s.precision.mean)} ({_f(s.precision.min)}-{_f(s.precision.max)}) "
            f"| {_f(s.recall.mean)} ({_f(s.recall.min)}-{_f(s.recall.max)}) | {_f(s.dice.mean)} ({_f(s.dice.min)}-{_f(s.dice.max)}) |"
        )
    out.append(f"| paper, branching-point model (physical phantom) | U-Net | 10 | 640 | above {paper.SEGMENTATION_BRANCH_ABOVE} | above {paper.SEGMENTATION_BRANCH_ABOVE} | above {paper.SEGMENTATION_BRANCH_ABOVE} |")
    return out


def _duration_table(results: EvalResults) -> list[str]:
    d = results.durations
    out = [
        "| state (run) | simulated s, median over trials (what a patient waits) | wall s, median |",
        "|---|---|---|",
    ]
    for name, s in d.states_s.items():
        out.append(f"| {name} | {s:.1f} | {d.states_wall_s.get(name, float('nan')):.1f} |")
    for run, states in d.per_method_s.items():
        for name, s in states.items():
            out.append(f"| {name} ({run}) | {s:.1f} | {d.per_method_wall_s.get(run, {}).get(name, float('nan')):.1f} |")
    out += ["", "Register's computation takes no mission time on the sim (the clock advances with motion and frames); "
            "its cost is the wall column. SliceMatch and Image are for all 100 targets of a trial."]
    return out


def _mission_table(results: EvalResults) -> list[str]:
    """The mission experiment: the shipped mission, whole, with the backend's own targets, once per trial."""
    m = results.mission
    if m is None:
        return []
    out = [
        "## The mission as it ships (its own targets, Contact to Lift)",
        "",
        "| state | simulated s, median over runs (what a patient waits) | wall s, median |",
        "|---|---|---|",
    ]
    out += [f"| {name} | {sec:.1f} | {m.states_wall_s.get(name, float('nan')):.1f} |" for name, sec in m.states_s.items()]
    t = m.mission_time_s
    out += [
        f"| **mission** | **{_f(m.median_s, '{:.1f}')}** ({_f(t.min, '{:.1f}')}-{_f(t.max, '{:.1f}')}) | |",
        "",
        f"{m.completed} / {m.runs} runs reached Done; {m.found} / {m.targets} targets imaged with an image plane within "
        f"{FOUND_WITHIN_MM:g} mm of them (Image's eps as shipped). One run per trial seed, `liverfsm run` with the "
        "evaluation's overrides below (Register's computation takes no mission time here: on an idle core it adds ~1 s).",
    ]
    return out


def _calibration_note(results: EvalResults) -> list[str]:
    s = results.targets.get("paper")
    r = results.registration.get("paper")
    if s is None:
        return ["The `paper` method was not run."]
    rows = []
    for e in HEADLINE_EPS_MM:
        ours = s.headline[f"{e:g}"].mean
        rows.append(f"±{e:g} mm: {_f(ours, '{:.1f}')}% vs {paper.SUCCESS_AVG[e]:.1f}% ({_f(None if ours is None else ours - paper.SUCCESS_AVG[e], '{:+.1f}')} points)")
    out = [f"The published method on the twin's `{results.profile}` profile against the paper's bench: " + "; ".join(rows) + "."]
    if r is not None:
        out.append(
            f"Registration Dice {_f(r.before['dice'].mean)} -> {_f(r.after['dice'].mean)} against the paper's "
            f"{paper.REGISTRATION_BEFORE['dice']:.2f} -> {paper.REGISTRATION_AFTER['dice']:.2f}."
        )
    return out


def _probe_error(profile: str) -> str:
    """The profile's probe-calibration error, in words."""
    from liverfsm.drivers.sim.profiles import PROFILE_NAMES, sim_profile

    if profile not in PROFILE_NAMES:
        return "unknown"
    c = sim_profile(profile).calibration  # type: ignore[arg-type]
    return f"{c.probe_offset_mm:g} mm per axis and {c.probe_tilt_deg:g} degrees"


def write_report(results: EvalResults, path: Path, plots: list[str], command: str | None = None) -> Path:
    """Write the report to ``path``; ``plots`` are file names beside it; ``command`` regenerates it."""
    lines = [*_intro(results, command), *_sections(results), *_how_trials_run()]
    if plots:
        lines += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    path.write_text("\n".join(lines))
    return path


def _intro(results: EvalResults, command: str | None) -> list[str]:
    """The title, what ran (profile, seeds, segmenters, versions, time) and the success criterion."""
    cfg = results.config
    return [
        "# Evaluation on the digital twin: the paper's experiments, methods side by side",
        "",
        *([f"Generated by `{command}` (do not edit by hand).", ""] if command else []),
        f"Profile `{results.profile}`; segmentation/registration seeds {results.seeds}; target-imaging seeds {results.target_seeds}; "
        f"{cfg.get('targets')} targets per trial on the paper's 10 x 10 grid (100 mm left-right x 20 mm inferior-superior, one depth). "
        f"Segmenters: {', '.join(f'{k}: {v}' for k, v in results.segmenter.items())}. "
        f"Versions: {', '.join(f'{k} {v}' for k, v in results.versions.items())}. This command: {results.wall_s:.0f} s wall "
        f"({cfg.get('workers')} workers; cached trials cost nothing); the trials took {results.durations.trials_wall_sum_s:.0f} s of worker wall time in all"
        + (f"; CPU time of the trials {results.cpu_s:.0f} s" if results.cpu_s is not None else "") + ".",
        "",
        *([f"**Unfinished evaluation: {len(results.trials)} of {results.planned_trials} planned trials are in this report.**", ""]
          if len(results.trials) < results.planned_trials else []),
        f"The paper's figures are **{paper.LABEL}**; ours are measured on the simulator. "
        "Success at scan range eps: some image plane within 0.5 mm of the target's true plane, target in view. "
        "Each target is imaged once at r_x and the true distance d of that plane from the target is read from the probe's "
        "true pose; frames every 1 mm over r_x +- eps would have found it exactly when d <= eps + 0.5 mm "
        "(liverfsm/eval/success.py). Targets of a trial whose mission aborted count as missed.",
        "",
    ]


def _sections(results: EvalResults) -> list[str]:
    """The experiments' tables, each with what its numbers mean."""
    return [
        "## Headline (target imaging, mean over trials)",
        "",
        headline_table(results),
        "",
        "## Target imaging (the paper's table)",
        "",
        *_success_tables(results),
        "## Registration (the paper's coordinate-mapping table, means over trials)",
        "",
        *_registration_table(results),
        "",
        "Before: H' (H_US moved by the centroid translation, with the table-orientation prior) against H_CT; "
        "after: under the registration (surface: the ICP's start and result). Errors at the grid targets, pooled: "
        "the TRE is |T_base_from_ct(g) - p| against the target's true position p; the registration error in the probe's frame is "
        "against where the calibrated probe, on the skin above the target, images it. The difference is the probe's "
        f"tool-calibration error (`{results.profile}`: {_probe_error(results.profile)}): every image the probe takes carries it, the "
        "registration absorbs it and imaging with the same probe cancels it, so no registration can remove it from the TRE and "
        "the probe-frame error is what decides whether a target is imaged. The true mapping's row is the overlap under the mapping "
        "the probe's images really obey: what a perfect rigid registration would score, below 1 because the probe compresses the "
        "tissue and segmentation is imperfect (a registration can edge past it by fitting those).",
        "",
        "## Segmentation (per-frame means over the acquired frames of each trial)",
        "",
        *_segmentation_table(results),
        "",
        "## Time",
        "",
        *_duration_table(results),
        "",
        f"Wall time per trial: {_f(results.durations.trial_wall_s.mean, '{:.0f}')} s mean "
        f"({_f(results.durations.trial_wall_s.min, '{:.0f}')}-{_f(results.durations.trial_wall_s.max, '{:.0f}')} s).",
        "",
        *_mission_table(results),
        *([""] if results.mission is not None else []),
        "## The `paper` method against the paper",
        "",
        *_calibration_note(results),
        "",
        "What this means and what would bring the twin's bench closer to the physical one: docs/evaluation-notes.md.",
        "",
    ]


def _how_trials_run() -> list[str]:
    return [
        "## How the trials run (what differs from a plain `liverfsm run`)",
        "",
        "- One trial = one seed: the phantom, its placement on the table, the tool-calibration errors and the noise "
        "(`drivers.seed = --seed + trial`). The grid targets go in as `inputs.targets={file: targets.csv}`.",
        "- Contact..Acquire runs once per trial and every method resumes from its checkpoint "
        "(`Engine(resume_from=, resume_at=)`); Register runs once per variant (`best` serves `default` and `no_slice_match`).",
        "- With the segmentation experiment on, every run of a trial has `drivers.label_acquisitions=true`: the twin's truth "
        "observer keeps the truth masks of Acquire's frames (`truth/Acquire.npz`); the mission's Acquire is unchanged.",
        f"- Overrides on every run: `{' '.join(TIMEOUTS)}` (the mission's limits are sized for its 6 default targets, and "
        "count wall time too, which a loaded machine must not change), and "
        f"`{' '.join(DETERMINISTIC)}` (Register's wall time would advance the sim's clock and, through the force sensor's "
        "drift, change the frames after it with the machine's load; mission time counts motion and frames only).",
        "- `paper`: Register `method=paper, min_quality=0` (the authors had no quality gate); SliceMatch `mode=single, "
        "n_waypoints=21, reference=axial, score=omia, max_shift_mm=null` (21 waypoints over 20 mm, as the authors; the "
        "mission's sweep mode shoots 11, 2 mm apart). `no_slice_match` and `surface`: SliceMatch with one waypoint "
        "at g_hat (r = g_hat). `surface`: `states.Register.plugin=surface_register`. `paper` and `surface` run without "
        "SlipCheck (`states.SlipCheck.params.enabled=false`: the confluence's re-check uses the vessels and is not the "
        "authors'); `default` and `no_slice_match` keep it.",
        "- Image runs with `eps_mm=0` (one frame per target at r_x); every eps is derived from that frame's true plane distance.",
        "",
    ]


def write_plots(results: EvalResults, out: Path) -> list[str]:
    """The paper's success-rate figure, registration, segmentation and error plots (PNG)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    written: list[str] = []
    if results.targets:
        written += _plot_success(plt, results, out)
        written += _plot_target_errors(plt, results, out)
    if results.registration:
        written += _plot_registration(plt, results, out)
    if results.segmentation:
        written += _plot_segmentation(plt, results, out)
    return written


PLOT_COLOURS = {"paper": "tab:orange", "default": "tab:blue", "no_slice_match": "tab:green", "surface": "tab:red"}


def _plot_success(plt: Any, results: EvalResults, out: Path) -> list[str]:
    """The paper's figure: targets found against the scan range, the twin's methods and the paper's points."""
    colours = PLOT_COLOURS
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, s in results.targets.items():
        if not s.mean:
            continue
        eps = np.asarray(s.eps_mm)
        c = colours.get(name)
        ax.plot(eps, 100 * np.asarray(s.mean), color=c, label=f"{name} (twin)")
        ax.fill_between(eps, 100 * np.asarray(s.worst), 100 * np.asarray(s.best), color=c, alpha=0.15)
    pe = list(paper.SUCCESS_EPS_MM)
    ax.errorbar(pe, [paper.SUCCESS_AVG[e] for e in pe],
                yerr=[[paper.SUCCESS_AVG[e] - paper.SUCCESS_LOW[e] for e in pe], [paper.SUCCESS_HIGH[e] - paper.SUCCESS_AVG[e] for e in pe]],
                fmt="ks", capsize=3, label="paper (physical phantom)")
    ax.set_xlabel("scan range eps (mm)")
    ax.set_ylabel("targets found (%)")
    ax.set_ylim(0, 100)
    ax.set_xlim(0, 10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(f"Success rate vs scan range ({results.profile}); band: best-worst trial")
    fig.tight_layout()
    fig.savefig(out / "success_vs_eps.png", dpi=110)
    plt.close(fig)
    return ["success_vs_eps.png"]


def _plot_target_errors(plt: Any, results: EvalResults, out: Path) -> list[str]:
    """Target-plane error and TRE per method (box plots)."""
    written: list[str] = []
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    names = [n for n, s in results.targets.items() if s.plane_errors_mm]
    if names:
        axes[0].boxplot([results.targets[n].plane_errors_mm for n in names], tick_labels=names, showfliers=False)
        axes[0].set_ylabel("|r_x - p_x| (mm)")
        axes[0].set_title("target-plane error")
        axes[1].boxplot([results.targets[n].tre_mm for n in names], tick_labels=names, showfliers=False)
        axes[1].set_ylabel("|g_hat - p| (mm)")
        axes[1].set_title("TRE at the targets (incl. calibration error)")
        for a in axes:
            a.tick_params(axis="x", labelrotation=20)
            a.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "target_errors.png", dpi=110)
        written.append("target_errors.png")
    plt.close(fig)
    return written


def _plot_registration(plt: Any, results: EvalResults, out: Path) -> list[str]:
    """3D precision, recall and Dice before and after each registration, beside the paper's."""
    keys = ("precision", "recall", "dice")
    groups = [("paper (phantom)", paper.REGISTRATION_BEFORE, paper.REGISTRATION_AFTER)]
    for v, r in results.registration.items():
        groups.append((v, {k: r.before[k].mean or 0.0 for k in keys}, {k: r.after[k].mean or 0.0 for k in keys}))
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6), sharey=True)
    x = np.arange(len(groups))
    for a, k in zip(axes, keys):
        a.bar(x - 0.2, [g[1][k] for g in groups], 0.4, label="before")
        a.bar(x + 0.2, [g[2][k] for g in groups], 0.4, label="after")
        a.set_xticks(x, [g[0] for g in groups], rotation=20, fontsize=8)
        a.set_title(f"3D {k}")
        a.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    axes[0].set_ylim(0, 1)
    fig.tight_layout()
    fig.savefig(out / "registration.png", dpi=110)
    plt.close(fig)
    return ["registration.png"]


def _plot_segmentation(plt: Any, results: EvalResults, out: Path) -> list[str]:
    """The segmenters' precision, recall and Dice over the acquired frames (range: trials)."""
    keys = ("precision", "recall", "dice")
    fig, ax = plt.subplots(figsize=(6, 3.6))
    x = np.arange(len(keys))
    for i, s in enumerate(results.segmentation):
        means = [getattr(s, k).mean or 0.0 for k in keys]
        lo = [m - (getattr(s, k).min or 0.0) for m, k in zip(means, keys)]
        hi = [(getattr(s, k).max or 0.0) - m for m, k in zip(means, keys)]
        ax.bar(x + (i - 0.5) * 0.4, means, 0.4, yerr=[lo, hi], capsize=3, label=f"{s.model} ({s.kind})")
    ax.axhline(paper.SEGMENTATION_BRANCH_ABOVE, color="k", ls="--", lw=1, label="paper: branch model > 0.85 (phantom)")
    ax.set_xticks(x, keys)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title("segmentation over the acquired frames (range: trials)")
    fig.tight_layout()
    fig.savefig(out / "segmentation.png", dpi=110)
    plt.close(fig)
    return ["segmentation.png"]
