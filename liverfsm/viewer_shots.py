"""Pictures of a recording in the real rerun viewer, as a reviewer without a GPU would see it.

The viewer runs on software Vulkan (Mesa's lavapipe) under a virtual X server (Xvfb): the GL
backend fails on software rendering, and with Xvfb's Composite extension on the window stays
black, so Xvfb runs with ``-extension Composite`` (which disables it). ``rerun
--screenshot-to`` pictures a recording as it opens, with the time cursor at its start (the
blueprint has no time-cursor field in 0.41), so :func:`screenshots_at` drives a viewer through
rerun's ViewerClient instead: it puts the time cursor at given mission times and saves one
picture each, with the problems each view reports there.

Debian packages: xvfb, mesa-vulkan-drivers, libvulkan1 (install.sh adds them when root).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator, Sequence

WINDOW = (1920, 1080)


class ViewerUnavailable(RuntimeError):
    """The real viewer cannot run here (no Xvfb, no Vulkan driver, no rerun executable)."""


def rerun_executable() -> Path:
    exe = Path(sys.executable).with_name("rerun")
    if not exe.exists():
        found = shutil.which("rerun")
        if found is None:
            raise ViewerUnavailable("no rerun executable beside this Python or on PATH")
        exe = Path(found)
    return exe


def vulkan_driver_present() -> bool:
    """A Vulkan ICD is installed (mesa-vulkan-drivers puts lavapipe's here)."""
    dirs = [Path("/usr/share/vulkan/icd.d"), Path("/etc/vulkan/icd.d")]
    return any(d.is_dir() and any(d.glob("*.json")) for d in dirs)


def _free_display() -> int:
    for n in range(97, 200):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            return n
    raise ViewerUnavailable("no free X display number in :97..:199")


@contextlib.contextmanager
def virtual_display(size: tuple[int, int] = WINDOW) -> Iterator[str]:
    """An Xvfb server of our own for the block: yields its DISPLAY (e.g. ``:98``), stops it after."""
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        raise ViewerUnavailable("Xvfb is not installed (apt-get install xvfb; install.sh does it as root)")
    if not vulkan_driver_present():
        raise ViewerUnavailable("no Vulkan driver (apt-get install mesa-vulkan-drivers libvulkan1)")
    n = _free_display()
    proc = subprocess.Popen([xvfb, f":{n}", "-screen", "0", f"{size[0]}x{size[1]}x24", "-extension", "Composite", "-nolisten", "tcp"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while not Path(f"/tmp/.X11-unix/X{n}").exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise ViewerUnavailable(f"Xvfb :{n} did not start")
            time.sleep(0.05)
        yield f":{n}"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _viewer_env(display: str) -> dict[str, str]:
    runtime = Path(f"/tmp/liverfsm-xdg-{os.getuid()}")
    runtime.mkdir(mode=0o700, exist_ok=True)
    return {**os.environ, "DISPLAY": display, "XDG_RUNTIME_DIR": str(runtime), "WAYLAND_DISPLAY": "", "RUST_LOG": "warn"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sized_viewer(folder: Path, size: tuple[int, int] = WINDOW) -> Path:
    """An executable that starts the rerun viewer with a window of ``size``.

    ViewerClient.spawn passes no window size, and the viewer opens at the size its saved app
    state remembers, or at its default (1600 wide) on a machine where it never ran: pictures of
    another size. The wrapper adds ``--window-size``.
    """
    wrapper = folder / "rerun"
    wrapper.write_text(f'#!/bin/sh\nexec "{rerun_executable()}" --window-size {size[0]}x{size[1]} "$@"\n')
    wrapper.chmod(0o755)
    return wrapper


def screenshots_at(rrd: Path, shots: Sequence[tuple[float, Path]], display: str, settle_s: float = 5.0) -> dict[Path, list[str]]:
    """One picture per (mission time s, PNG path) of WINDOW's size, the viewer paused there in the recording's own layout; returns each picture's view reports."""
    from rerun.experimental import ViewerClient  # experimental API: imported where used

    old = os.environ.copy()
    os.environ.update(_viewer_env(display))
    try:
        with tempfile.TemporaryDirectory(prefix="liverfsm-viewer-") as folder:
            client = ViewerClient.spawn(port=_free_port(), executable_path=str(_sized_viewer(Path(folder))), hide_welcome_screen=True, detach_process=False)
    finally:
        os.environ.clear()
        os.environ.update(old)
    reports: dict[Path, list[str]] = {}
    try:
        client.open([str(Path(rrd).resolve())])
        time.sleep(settle_s)
        for t_s, _ in shots:  # first visit each time: the viewer loads (and decodes) the chunks there lazily
            client.set_time("mission_time", duration=float(t_s), play_state="paused")
            time.sleep(settle_s)
        for t_s, png in shots:
            client.set_time("mission_time", duration=float(t_s), play_state="paused")
            time.sleep(settle_s)
            client.save_screenshot(str(Path(png).resolve()))
            state = client.get_state()
            reports[png] = [f"{v.name}: {r}" for v in state.views for r in v.reports]
    finally:
        client.quit()
    return reports
