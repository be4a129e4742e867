"""One synthetic record: population, simulation and measured tracks."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from satp.console import progress
from satp.data.synth.kinematics import Tracks, measure
from satp.data.synth.motion import SimRows, simulate
from satp.data.synth.paths import PathSet, pedestrian_paths, vehicle_paths
from satp.data.synth.population import Population, draw_population
from satp.data.synth.scene import MOVES, RIGHT, Scene

SIND_DT = 3.0 / 29.97  # s: SinD track step (29.97 Hz raw video / 3)
INTERACTION_DT = 0.1  # s

VIOLATION_NONE = "No violation of traffic lights"
VIOLATION_RED = "red-light running"
VIOLATION_YELLOW = "yellow-light running "  # the trailing space is in the real files

BEHAVIOUR_KEYS = ("density", "runner_share", "runner_share_2w", "jaywalker_share", "noise_m", "warmup_s")


@dataclass
class RecordData:
    """Everything generated for one record (vehicles: kinds 0/1; pedestrians: kind 2)."""

    scene: Scene
    dt: float
    n_frames: int
    veh_pop: Population
    ped_pop: Population
    vpaths: PathSet
    ppaths: PathSet
    veh: Tracks
    ped: Tracks
    veh_sim: SimRows
    ped_sim: SimRows

    def cross_type(self) -> np.ndarray:
        """SinD CrossType per vehicle of ``veh_pop`` (from the path actually driven)."""
        names = np.array([MOVES[m][1] for m in range(4)], dtype=object)
        return names[self.vpaths.move[self.veh_pop.path]]

    def violation(self) -> np.ndarray:
        """Signal_Violation_Behavior per vehicle: light state when its front crossed the stop line."""
        controlled = self.vpaths.move[self.veh_pop.path] != RIGHT
        cl = self.veh_sim.cross_light
        out = np.full(len(cl), VIOLATION_NONE, dtype=object)
        out[controlled & (cl == 0)] = VIOLATION_RED
        out[controlled & (cl == 3)] = VIOLATION_YELLOW
        return out


def split_params(params: dict) -> tuple[dict, dict]:
    """Split keyword parameters into Scene fields and behaviour settings; reject unknown keys."""
    fields = {f.name for f in dataclasses.fields(Scene)}
    bad = set(params) - fields - set(BEHAVIOUR_KEYS)
    if bad:
        raise ValueError(f"unknown synth parameter(s) {sorted(bad)}; scene: {sorted(fields)}, behaviour: {BEHAVIOUR_KEYS}")
    return {k: v for k, v in params.items() if k in fields}, {k: v for k, v in params.items() if k not in fields}


def generate_record(
    scene: Scene,
    types: dict[str, tuple],
    minutes: float,
    seed: int | list[int],
    dt: float,
    density: float = 1.0,
    runner_share: float = 0.04,
    runner_share_2w: float = 0.5,
    jaywalker_share: float = 0.15,
    noise_m: float = 0.03,
    warmup_s: float = 45.0,
    label: str = "",
) -> RecordData:
    """Simulate ``minutes`` of traffic (after ``warmup_s`` s of warm-up) at step ``dt`` s."""
    rng = np.random.default_rng(seed)
    n_frames = int(round(minutes * 60.0 / dt))
    k0 = -int(round(warmup_s / dt))
    vpaths, lookup = vehicle_paths(scene)
    ppaths = pedestrian_paths(scene)
    pop = draw_population(
        rng, scene, vpaths, lookup, ppaths, k0 * dt, n_frames * dt, types,
        density=density, runner_share=runner_share, runner_share_2w=runner_share_2w,
        jaywalker_share=jaywalker_share,
    )
    veh_pop = _subset(pop, pop.kind != 2)
    ped_pop = _subset(pop, pop.kind == 2)
    with progress(total=2 * (n_frames - k0), desc=f"synth {label}".strip(), unit="step", leave=False) as bar:
        veh_sim = simulate(veh_pop, vpaths, scene, dt, k0, n_frames, follow=True, progress=bar)
        ped_sim = simulate(ped_pop, ppaths, scene, dt, k0, n_frames, follow=False, progress=bar)
    veh = measure(veh_sim, veh_pop, vpaths, dt, rng, noise_m)
    ped = measure(ped_sim, ped_pop, ppaths, dt, rng, noise_m)
    return RecordData(scene, dt, n_frames, veh_pop, ped_pop, vpaths, ppaths, veh, ped, veh_sim, ped_sim)


def _subset(pop: Population, mask: np.ndarray) -> Population:
    return Population(**{f.name: getattr(pop, f.name)[mask] for f in dataclasses.fields(Population)})
