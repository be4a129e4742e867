"""Figure of the generated paths over the intersection."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

from satp.io import atomic_path  # noqa: E402
from satp.data.synth.scene import Scene  # noqa: E402

COLOURS = {
    "car": "tab:blue", "truck": "tab:brown", "bus": "tab:brown", "truck_bus": "tab:brown",
    "motorcycle": "tab:orange", "bicycle": "tab:green", "tricycle": "tab:olive",
    "pedestrian": "tab:purple", "pedestrian/bicycle": "tab:purple",
}


def _draw_scene(ax, scene: Scene) -> None:
    r = scene.arm_length
    for arm in range(4):
        for side in (-1, 1):
            p = scene.point(arm, np.array([scene.crosswalk - scene.crosswalk_width / 2, r]), side * scene.half_width)
            ax.plot(p[:, 0], p[:, 1], color="0.3", lw=1.2)
        p = scene.point(arm, np.array([scene.stop_line, r]), 0.0)
        ax.plot(p[:, 0], p[:, 1], color="0.6", lw=0.8, ls="--")
        sl = scene.point(arm, scene.stop_line, np.array([0.0, scene.half_width]))
        ax.plot(sl[:, 0], sl[:, 1], color="red", lw=1.5)
        for lo in np.linspace(-scene.half_width, scene.half_width, 9):
            c = scene.point(arm, np.array([scene.crosswalk - scene.crosswalk_width / 2, scene.crosswalk + scene.crosswalk_width / 2]), lo)
            ax.plot(c[:, 0], c[:, 1], color="0.75", lw=2.5, solid_capstyle="butt")


def plot_paths(
    tracks: pl.DataFrame,
    scene: Scene,
    png: str | Path,
    title: str,
    violators: set | None = None,
    max_tracks: int = 400,
) -> Path:
    """Draw every track (columns track_id, agent_type, x, y) over the scene and save a PNG.

    Red-light runners (``violators``: track ids) are drawn as thick red lines.
    """
    png = Path(png)
    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    _draw_scene(ax, scene)
    ids = tracks["track_id"].unique(maintain_order=True).to_list()[:max_tracks]
    sub = tracks.filter(pl.col("track_id").is_in(ids))
    seen = set()
    for (tid, typ), g in sub.group_by(["track_id", "agent_type"], maintain_order=True):
        bad = violators is not None and tid in violators
        lab = typ if typ not in seen else None
        seen.add(typ)
        ax.plot(g["x"], g["y"], lw=2.0 if bad else 0.7, alpha=0.9 if bad else 0.5,
                color="red" if bad else COLOURS.get(typ, "k"), label=lab, zorder=3 if bad else 2)
    if violators:
        ax.plot([], [], color="red", lw=2.0, label="red-light running")
    ox, oy = scene.origin
    ax.set_xlim(ox - scene.arm_length, ox + scene.arm_length)
    ax.set_ylim(oy - scene.arm_length, oy + scene.arm_length)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    ax.grid(alpha=0.2)
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return png


def plot_sind_record(folder: Path, scene: Scene, png: str | Path) -> Path:
    """Plot one SinD-layout record folder (vehicles and pedestrians)."""
    folder = Path(folder)
    cols = ["track_id", "agent_type", "x", "y"]
    veh = pl.read_csv(folder / "Veh_smoothed_tracks.csv", columns=cols, schema_overrides={"track_id": pl.String})
    ped = pl.read_csv(folder / "Ped_smoothed_tracks.csv", columns=cols, schema_overrides={"track_id": pl.String})
    meta = pl.read_csv(folder / "Veh_tracks_meta.csv", schema_overrides={"trackId": pl.String})
    bad = set(meta.filter(pl.col("Signal_Violation_Behavior") == "red-light running")["trackId"].to_list())
    return plot_paths(pl.concat([veh, ped]), scene, png, f"synthetic SinD {folder.name}: paths", bad)


def plot_interaction(folder: Path, scene: Scene, png: str | Path) -> Path:
    """Plot one INTERACTION-layout scenario folder."""
    folder = Path(folder)
    cols = ["track_id", "agent_type", "x", "y"]
    veh = pl.read_csv(folder / "vehicle_tracks_000.csv", columns=cols, schema_overrides={"track_id": pl.String})
    ped = pl.read_csv(folder / "pedestrian_tracks_000.csv", columns=cols, schema_overrides={"track_id": pl.String})
    return plot_paths(pl.concat([veh, ped]), scene, png, f"synthetic INTERACTION {folder.name}: paths")
