"""Median (and p90) time per simulated B-mode frame at the default size, one thread.

Run: ``python benchmarks/sim_frame.py [--frames 200] [--profile bench] [--baseline bench_linear]``.
Poses are drawn at random on the body's top (x, y within the central region, random yaw within
10 degrees, 10 mm into the surface, 5-25 N). ``--baseline`` renders the same poses through a
second profile in the same process, interleaved frame by frame so that the machine's load
weighs on both alike, and prints the ratio of the medians. Also prints the camera's time per
RGB-D frame.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from liverfsm.drivers.base import Calibration  # noqa: E402
from liverfsm.drivers.sim.camera_render import CameraRenderer  # noqa: E402
from liverfsm.drivers.sim.phantom import make_phantom  # noqa: E402
from liverfsm.drivers.sim.profiles import PROFILE_NAMES, sim_profile  # noqa: E402
from liverfsm.drivers.sim.ultrasound import UltrasoundSim  # noqa: E402
from liverfsm.geometry import make_T, probe_down_pose  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--profile", default="bench", choices=PROFILE_NAMES)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline", default=None, choices=PROFILE_NAMES, help="a second profile timed on the same poses, interleaved")
    args = ap.parse_args()

    t0 = time.perf_counter()
    phantom = make_phantom(args.seed)
    t_phantom = time.perf_counter() - t0
    profile = sim_profile(args.profile)
    sim = UltrasoundSim(phantom, profile.ultrasound, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    poses = []
    for _ in range(args.frames):
        x, y = rng.uniform(-80, 60), rng.uniform(-70, 70)
        top = float(phantom.surface_z_mm(np.array(x), np.array(y)))
        poses.append((probe_down_pose(np.array([x, y, top - 10.0]), rng.uniform(-0.17, 0.17)), rng.uniform(5, 25)))
    base = None if args.baseline is None else UltrasoundSim(phantom, sim_profile(args.baseline).ultrasound, seed=args.seed)
    for T, f in poses[:5]:
        sim.render(T, f)
        if base is not None:
            base.render(T, f)
    times, cpu, base_times = [], [], []
    for T, f in poses:
        t, c = time.perf_counter(), time.process_time()
        sim.render(T, f)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        if base is not None:
            t = time.perf_counter()
            base.render(T, f)
            base_times.append(time.perf_counter() - t)
    ms = np.asarray(times) * 1e3
    rows, cols = sim.shape
    print(f"phantom build (seed {args.seed}, {phantom.spec.ct_spacing_mm} mm): {t_phantom:.2f} s")
    print(
        f"ultrasound {rows}x{cols} ({args.profile}): median {np.median(ms):.2f} ms, "
        f"p90 {np.percentile(ms, 90):.2f} ms over {len(ms)} frames (CPU time median {np.median(cpu) * 1e3:.2f} ms)"
    )
    if base_times:
        bms = np.asarray(base_times) * 1e3
        print(f"baseline {args.baseline}: median {np.median(bms):.2f} ms; ratio {args.profile} / {args.baseline} {np.median(ms) / np.median(bms):.2f}")
    print(f"load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    cam = CameraRenderer(phantom, profile.camera, seed=args.seed)
    T_bp = make_T(translation=np.array([480.0, 0.0, 0.0]))
    T_tc = Calibration().T_tcp_from_camera()
    cam_times = []
    for i in range(30):
        T_bc = probe_down_pose(np.array([480.0 + rng.uniform(-60, 60), rng.uniform(-60, 60), 400.0])) @ T_tc
        t = time.perf_counter()
        cam.render(T_bc, T_bp, t_s=0.1 * i)
        cam_times.append(time.perf_counter() - t)
    cms = np.asarray(cam_times[3:]) * 1e3
    p = cam.params
    print(f"camera {p.width}x{p.height}: median {np.median(cms):.1f} ms, p90 {np.percentile(cms, 90):.1f} ms")


if __name__ == "__main__":
    main()
