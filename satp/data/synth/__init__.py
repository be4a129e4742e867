"""Synthetic signalized-intersection traffic in the exact SinD and INTERACTION raw layouts.

``synth_sind`` writes ``OUT_DIR/<City>/<record>/`` folders (vehicle and
pedestrian smoothed tracks, their metas, a traffic-light file and
``recording_metas.csv``); ``synth_interaction`` writes
``OUT_DIR/recorded_trackfiles/<NAME>/{vehicle,pedestrian}_tracks_000.csv``.
Same seed -> byte-identical files.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from satp.io import atomic_path, make_manifest, write_json
from satp.data.synth.generate import (
    INTERACTION_DT, SIND_DT, RecordData, generate_record, split_params,
)
from satp.data.synth.population import INTERACTION_TYPES, SIND_TYPES
from satp.data.synth.scene import INTERACTION_SCENE, SIND_SCENE, Scene
from satp.data.synth.writers import write_interaction, write_sind_record

__all__ = [
    "synth_sind", "synth_interaction", "generate_record", "RecordData", "Scene",
    "SIND_SCENE", "INTERACTION_SCENE", "SIND_DT", "INTERACTION_DT",
]


def _manifest(out_dir: Path, name: str, params: dict, files: list[Path]) -> None:
    m = make_manifest(f"synth_{name}", inputs={}, params=json.loads(json.dumps(params, default=str)))
    m["outputs"] = sorted(str(p.relative_to(out_dir)) for p in files)
    write_json(out_dir / f"manifest_synth_{name}.json", m)


def synth_sind(
    out_dir: str | Path,
    records: int = 1,
    minutes: float = 1.0,
    seed: int = 0,
    city: str = "Synthetic",
    **scene_params,
) -> list[Path]:
    """Write ``records`` SinD-layout records of ``minutes`` min each under ``out_dir/city``.

    Record ``r`` (folder ``syn_<r>``, r = 1..records) uses seed ``[seed, r]``.
    ``scene_params``: any :class:`Scene` field (metres, seconds) and the
    behaviour settings ``density`` (x Tianjin arrival rates), ``runner_share``
    (motor vehicles ignoring red), ``runner_share_2w`` (two-wheelers),
    ``jaywalker_share`` (pedestrians), ``noise_m`` (m), ``warmup_s`` (s).
    Returns the record folders written.
    """
    if records < 1 or not minutes > 0:
        raise ValueError(f"synth sind: records ({records}) must be >= 1 and minutes ({minutes}) > 0")
    out_dir = Path(out_dir)
    sp, bp = split_params(scene_params)
    scene = dataclasses.replace(SIND_SCENE, **sp)
    folders = []
    for r in range(1, records + 1):
        name = f"syn_{r}"
        rec = generate_record(scene, SIND_TYPES, minutes, [seed, r], SIND_DT, label=name, **bp)
        folder = out_dir / city / name
        with atomic_path(folder) as tmp:
            tmp.mkdir(parents=True)
            write_sind_record(rec, tmp, name, r, city, np.random.default_rng([seed, r, 1]))
        folders.append(folder)
    params = {"records": records, "minutes": minutes, "seed": seed, "city": city, **scene_params}
    _manifest(out_dir, "sind", params, folders)
    return folders


def synth_interaction(
    out_dir: str | Path,
    scenario: str = "SYN_Intersection_VA",
    minutes: float = 1.0,
    seed: int = 0,
    **params,
) -> Path:
    """Write an INTERACTION-layout scenario (10 Hz) under ``out_dir/recorded_trackfiles/scenario``.

    The scene differs from SinD on purpose (skewed arms, wider lanes, no bike
    lane, higher speeds, car/truck_bus only in the vehicle file; pedestrians
    and cyclists as ``pedestrian/bicycle`` in the pedestrian file). ``params``
    as in :func:`synth_sind`. Returns the scenario folder.
    """
    if not minutes > 0:
        raise ValueError(f"synth interaction: minutes ({minutes}) must be > 0")
    out_dir = Path(out_dir)
    sp, bp = split_params(params)
    bp.setdefault("runner_share", 0.03)
    bp.setdefault("runner_share_2w", 0.1)
    bp.setdefault("jaywalker_share", 0.1)
    scene = dataclasses.replace(INTERACTION_SCENE, **sp)
    rec = generate_record(scene, INTERACTION_TYPES, minutes, [seed, 0, 7], INTERACTION_DT, label=scenario, **bp)
    folder = out_dir / "recorded_trackfiles" / scenario
    with atomic_path(folder) as tmp:
        tmp.mkdir(parents=True)
        write_interaction(rec, tmp)
    _manifest(out_dir, "interaction", {"scenario": scenario, "minutes": minutes, "seed": seed, **params}, [folder])
    return folder
