"""A heads-up display of a Track drawn with matplotlib: a top-down map (east right, north up)
with each drone's trail in its team's colour, the zones and the ceiling, per-drone battery
bars, the latest events and the episode clock.

``hud_frame(track, tick)`` gives one frame as an RGB array (the envs' ``render_mode =
"telemetry"``); ``write_gif(track, path)`` animates the episode (matplotlib.animation with
Pillow), drawing at most ``max_frames`` evenly spaced ticks so a long episode stays quick.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from matplotlib import animation, patches
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..fileio import atomic_write
from .track import Track

TEAM_COLOR = {"blue": "#2673ff", "red": "#ff3333"}
DOWN_COLOR = "#808080"
ZONE_STYLE = {
    "geofence": dict(edgecolor="#e6b800", facecolor="none", linewidth=1.5, linestyle="--"),
    "no_fly": dict(edgecolor="#cc0000", facecolor="#ff000030", linewidth=1.0),
    "civilian": dict(edgecolor="#ff8c00", facecolor="#ff8c0030", linewidth=1.0),
}
TRAIL_S = 15.0
EVENTS_SHOWN = 6
SIZE_PX = (960, 600)
DPI = 100
GIF_DPI = 72  # GIF frames a little smaller: a quarter of the pixels to draw and quantise


class _Hud:
    """A figure whose artists are updated in place per tick (what makes a GIF cheap)."""

    def __init__(self, track: Track, dpi: int = DPI) -> None:
        if track.ticks == 0:
            raise ValueError("the track has no ticks to draw")
        self.track = track
        # A figure of its own on an off-screen canvas: no pyplot, no window, nothing global.
        self.fig = Figure(figsize=(SIZE_PX[0] / DPI, SIZE_PX[1] / DPI), dpi=dpi)
        FigureCanvasAgg(self.fig)
        self.fig.patch.set_facecolor("white")
        grid = self.fig.add_gridspec(2, 2, width_ratios=[1.7, 1.0], height_ratios=[1.0, 1.1], left=0.06, right=0.98, top=0.92, bottom=0.07, wspace=0.18, hspace=0.3)
        self.map = self.fig.add_subplot(grid[:, 0])
        self.bars = self.fig.add_subplot(grid[0, 1])
        self.log = self.fig.add_subplot(grid[1, 1])
        self.title = self.fig.suptitle(track.title, fontsize=11, x=0.06, ha="left")
        self._map()
        self._battery()
        self.log.set_axis_off()
        self.log.set_title("events", fontsize=9, loc="left")
        self.log_text = self.log.text(0.0, 1.0, "", va="top", ha="left", family="monospace", fontsize=7.5, transform=self.log.transAxes)
        dt = float(track.t[1] - track.t[0]) if track.ticks > 1 else 0.05
        self.trail_ticks = max(1, round(TRAIL_S / dt))

    def _map(self) -> None:
        track, ax = self.track, self.map
        ax.set_aspect("equal")  # square metres
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.grid(True, linewidth=0.3)
        for zone in track.zones:
            if zone.polygon_ne is not None:
                ax.add_patch(patches.Polygon(np.asarray(zone.polygon_ne)[:, ::-1], closed=True, **ZONE_STYLE[zone.kind]))
            elif zone.circle_ner is not None:
                n, e, r = zone.circle_ner
                ax.add_patch(patches.Circle((e, n), r, **ZONE_STYLE[zone.kind]))
        flying_any = track.flying.any(axis=0)
        pts = track.pos[:, flying_any, :2].reshape(-1, 2) if flying_any.any() else track.pos[..., :2].reshape(-1, 2)
        extents = [pts]
        for zone in track.zones:
            if zone.polygon_ne is not None:
                extents.append(np.asarray(zone.polygon_ne))
            elif zone.circle_ner is not None:
                n, e, r = zone.circle_ner
                extents.append(np.array([[n - r, e - r], [n + r, e + r]]))
        allpts = np.concatenate(extents)
        lo, hi = allpts.min(0), allpts.max(0)
        pad = max(5.0, 0.08 * float((hi - lo).max()))
        ax.set_xlim(lo[1] - pad, hi[1] + pad)
        ax.set_ylim(lo[0] - pad, hi[0] + pad)
        self.shown = [d for d in range(track.drones) if flying_any[d]] or list(range(track.drones))
        self.trails = [ax.plot([], [], color=TEAM_COLOR.get(track.team[d], DOWN_COLOR), linewidth=1.0, alpha=0.7)[0] for d in self.shown]
        self.dots = ax.scatter(np.zeros(len(self.shown)), np.zeros(len(self.shown)), s=36, zorder=3, edgecolors="black", linewidths=0.5)
        self.clock = ax.text(0.01, 0.99, "", transform=ax.transAxes, va="top", ha="left", fontsize=10, family="monospace",
                             bbox=dict(facecolor="white", alpha=0.8, edgecolor="none"))
        ceiling = "no ceiling" if track.ceiling_m is None else f"ceiling {track.ceiling_m:g} m"
        origin = "default origin" if track.origin_is_default else f"origin {track.origin[0]:.5f}, {track.origin[1]:.5f}"
        ax.set_title(f"top-down, {ceiling}, {origin}", fontsize=9, loc="left")

    def _battery(self) -> None:
        ax, track = self.bars, self.track
        names = [track.names[d] for d in self.shown]
        y = np.arange(len(names))
        self.battery = ax.barh(y, np.zeros(len(names)), color=[TEAM_COLOR.get(track.team[d], DOWN_COLOR) for d in self.shown], height=0.7)
        ax.set_yticks(y, names, fontsize=7 if len(names) > 12 else 8)
        ax.invert_yaxis()
        ax.set_xlim(0.0, 1.0)
        ax.set_xticks([0.0, 0.5, 1.0], ["0", "50%", "100%"], fontsize=8)
        ax.set_title("battery", fontsize=9, loc="left")

    def update(self, tick: int) -> list:
        track = self.track
        if not 0 <= tick < track.ticks:
            raise IndexError(f"tick {tick} is outside the track's 0..{track.ticks - 1}")
        first = max(0, tick - self.trail_ticks)
        colors = []
        for line, d in zip(self.trails, self.shown):
            path = track.pos[first:tick + 1, d]
            line.set_data(path[:, 1], path[:, 0])
            colors.append(TEAM_COLOR.get(track.team[d], DOWN_COLOR) if track.flying[tick, d] else DOWN_COLOR)
        self.dots.set_offsets(track.pos[tick, self.shown][:, [1, 0]])
        self.dots.set_facecolors(colors)
        for bar, d, c in zip(self.battery, self.shown, colors):
            bar.set_width(float(np.clip(track.soc[tick, d], 0.0, 1.0)))
            bar.set_color(c)
        flying = int(track.flying[tick].sum())
        self.clock.set_text(f"t = {track.t[tick]:6.2f} s / {track.t[-1]:.2f} s\n{flying}/{track.drones} flying")
        recent = [e for e in track.events if e.t <= track.t[tick] + 1e-9][-EVENTS_SHOWN:]
        self.log_text.set_text("\n".join(f"{e.t:6.2f}  {e.text[:38]}" for e in recent) or "(none yet)")
        return [*self.trails, self.dots, *self.battery, self.clock, self.log_text]

    def rgb(self) -> np.ndarray:
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()


def hud_frame(track: Track, tick: int = -1) -> np.ndarray:
    """The HUD at ``tick`` (negative counts from the end) as an (H, W, 3) uint8 RGB array."""
    hud = _Hud(track)
    hud.update(tick % track.ticks if tick < 0 else tick)
    return hud.rgb()


def gif_ticks(track: Track, max_frames: int) -> np.ndarray:
    """The ticks a GIF shows: at most ``max_frames``, evenly spaced, always the first and last."""
    if max_frames < 1:
        raise ValueError("max_frames must be at least 1")
    count = min(max_frames, track.ticks)
    return np.unique(np.round(np.linspace(0, track.ticks - 1, count)).astype(int))


def write_gif(track: Track, path: str | Path, *, fps: int = 8, max_frames: int = 80, dpi: int = GIF_DPI) -> Path:
    """Animate ``track`` into a GIF at ``path`` (written atomically): ``max_frames`` evenly
    spaced ticks at most, so a 60 s episode (1,200 ticks) is 80 frames, a 10 s GIF at the
    default 8 fps, drawn in seconds rather than minutes."""
    if fps < 1:
        raise ValueError("fps must be at least 1")
    path = Path(path)
    ticks = gif_ticks(track, max_frames)
    hud = _Hud(track, dpi)
    movie = animation.FuncAnimation(hud.fig, hud.update, frames=[int(t) for t in ticks], blit=False, repeat=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".gif", dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    try:
        movie.save(tmp, writer=animation.PillowWriter(fps=fps))
        atomic_write(path, Path(tmp).read_bytes())
    finally:
        Path(tmp).unlink(missing_ok=True)
    return path
