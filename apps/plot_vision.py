"""The chapter-5 pictures of ``teleop plot`` for a ``dual_arm`` slave (its ``/vision`` topic).

* :func:`build_vision_figure` (Fig. 5.8): master (dashed) and slave (solid) tool
  velocities in the camera frame F_c, one panel per axis; black dashes mark the start and
  end of each S_O, red ones the switches to S_C.
* :func:`write_camera_frames` (Figs. 5.6-5.7): the camera view as PNG frames with Pillow —
  FoV bounds (32/24 px inside the image), the occluder's silhouette, the tool point
  (blue) and goal centroid (orange) with their trails and references (Fig. 5.5), the
  FSM state — and an animated GIF of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["build_vision_figure", "has_vision", "write_camera_frames"]


def has_vision(log: Any) -> bool:
    """The log is a ``dual_arm`` slave's (it has ``/vision``)."""
    return "/vision" in log.topics and len(log.topics["/vision"].get("t", ())) > 0


def _switches(c: dict[str, np.ndarray]) -> list[tuple[float, str, str]]:
    st = [str(x) for x in c["state"]]
    return [(float(c["t"][i]), st[i - 1], st[i]) for i in range(1, len(st)) if st[i] != st[i - 1]]


def build_vision_figure(log: Any) -> Figure:
    """Fig. 5.8 from the slave log."""
    c = log.topics["/vision"]
    t = c["t"]
    fig = Figure(figsize=(9, 7))
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    vm, vs = np.asarray(c["v_m_c"], float), np.asarray(c["v_s_c"], float)
    for i, (ax, name) in enumerate(zip(axes, ("x_c", "y_c", "z_c"))):
        ax.plot(t, vm[:, i], "--", color="C0", label="master (commanded)")
        ax.plot(t, vs[:, i], "-", color="C1", label="slave tool")
        ax.set_ylabel(f"v {name} [m/s]")
        for ts, a, b in _switches(c):
            if "S_O" in (a, b):
                ax.axvline(ts, color="k", ls="--", lw=0.8)
            elif b == "S_C":
                ax.axvline(ts, color="r", ls="--", lw=0.8)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Tool velocity in the camera frame (black: S_O start/end, red: switch to S_C)")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def write_camera_frames(log: Any, out_dir: str | Path, every_s: float = 0.25, width: int = 640,
                        height: int = 480) -> list[Path]:
    """PNG frames of the camera view every ``every_s`` s and ``camera.gif`` of them."""
    from PIL import Image, ImageDraw

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    c = log.topics["/vision"]
    t = np.asarray(c["t"], float)
    pt, pg = np.asarray(c["p_t"], float), np.asarray(c["p_g"], float)
    occ = np.asarray(c["occluder"], float).reshape(len(t), -1, 2)
    occ_n = np.asarray(c["occluder_n"], int)
    states = [str(x) for x in c["state"]]
    tref, gref = np.asarray(c["p_t_ref"], float), np.asarray(c["p_g_ref"], float)
    frames: list[Image.Image] = []
    written: list[Path] = []
    picks = np.searchsorted(t, np.arange(t[0], t[-1] + 1e-9, every_s))
    for j, i in enumerate(np.unique(np.clip(picks, 0, len(t) - 1))):
        img = Image.new("RGB", (width, height), (245, 245, 245))
        d = ImageDraw.Draw(img)
        d.rectangle([32, 24, width - 32, height - 24], outline=(150, 150, 150))
        if occ_n[i] >= 3:
            d.polygon([tuple(p) for p in occ[i, :occ_n[i]]], fill=(60, 170, 80), outline=(20, 90, 30))
        for trail, color in ((pt[1: i + 1], (40, 80, 220)), (pg[1: i + 1], (240, 130, 0))):  # [0]: before any tick
            pts = [tuple(p) for p in trail[::5] if np.all(np.abs(p) < 4 * max(width, height))]
            if len(pts) > 1:
                d.line(pts, fill=color, width=1)
        r = 6
        x, y = tref[i]
        d.ellipse([x - r, y - r, x + r, y + r], outline=(40, 80, 220))
        x, y = gref[i]
        d.line([x - r, y - r, x + r, y + r], fill=(220, 30, 30))
        d.line([x - r, y + r, x + r, y - r], fill=(220, 30, 30))
        x, y = pt[i]
        d.ellipse([x - 4, y - 4, x + 4, y + 4], fill=(40, 80, 220))
        x, y = pg[i]
        d.rectangle([x - 4, y - 4, x + 4, y + 4], fill=(240, 130, 0))
        d.text((10, 6), f"t = {t[i]:5.2f} s   {states[i]}", fill=(0, 0, 0))
        path = out / f"frame_{j:04d}.png"
        img.save(path)
        written.append(path)
        frames.append(img)
    if frames:
        gif = out / "camera.gif"
        frames[0].save(gif, save_all=True, append_images=frames[1:], duration=int(every_s * 1000), loop=0)
        written.append(gif)
    return written
