"""Scene geometry of the synthetic signalized four-arm intersection.

Arms are numbered counter-clockwise; arm ``i`` points from the centre along
the unit vector ``u_i`` (angle ``arm_deg[i]``). Traffic drives on the right:
an inbound lane of arm ``i`` lies to the right of the inbound direction
``-u_i``. Distances are metres from the intersection centre, measured along an
arm ("along") and across it ("lateral", positive to the left of ``u_i``).
Movements from arm ``i``: right turn -> arm ``i+1``, straight -> ``i+2``,
left turn -> ``i+3``, U-turn -> ``i``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: movement code -> (exit-arm offset, SinD CrossType)
MOVES: dict[int, tuple[int, str]] = {
    0: (2, "StraightCross"),
    1: (3, "LeftTurn"),
    2: (1, "RightTurn"),
    3: (0, "Others"),  # U-turn
}
STRAIGHT, LEFT, RIGHT, UTURN = 0, 1, 2, 3


@dataclass(frozen=True)
class Scene:
    """Geometry and signal plan of one intersection (metres, seconds).

    ``motor_lanes`` are lateral offsets (m, to the right of the travel
    direction) of the motor lanes, inner first; ``bike_lane`` the offset of the
    non-motorised lane (None: two-wheelers share the outer motor lane).
    """

    name: str = "sind"
    arm_deg: tuple[float, float, float, float] = (0.0, 90.0, 180.0, 270.0)
    half_width: float = 10.0  # road half width (m)
    motor_lanes: tuple[float, ...] = (2.0, 5.5)
    bike_lane: float | None = 8.5
    stop_line: float = 16.0  # distance of stop lines from the centre (m)
    crosswalk: float = 13.0  # crosswalk centre line (m)
    crosswalk_width: float = 4.0
    sidewalk: float = 11.5  # lateral offset of the sidewalk walking line (m)
    arm_length: float = 60.0  # where tracks start / end (m)
    origin: tuple[float, float] = (0.0, 0.0)
    # signal plan: phase A = arms 0 and 2, phase B = arms 1 and 3 (seconds)
    green: float = 26.0
    yellow: float = 3.0
    all_red: float = 1.0
    signal_offset: float = 7.0  # cycle time at t = 0 (s)
    extra: dict = field(default_factory=dict)

    @property
    def cycle(self) -> float:
        return 2.0 * (self.green + self.yellow + self.all_red)

    def u(self, arm: int | np.ndarray) -> np.ndarray:
        """Unit vectors (..., 2) pointing out of the centre along ``arm``."""
        a = np.deg2rad(np.asarray(self.arm_deg))[np.asarray(arm) % 4]
        return np.stack([np.cos(a), np.sin(a)], axis=-1)

    def n(self, arm: int | np.ndarray) -> np.ndarray:
        """Unit normals (..., 2), to the left of ``u(arm)``."""
        u = self.u(arm)
        return np.stack([-u[..., 1], u[..., 0]], axis=-1)

    def point(self, arm, along, lateral) -> np.ndarray:
        """Ground-frame point(s) (..., 2) at ``along``/``lateral`` of ``arm``."""
        along = np.asarray(along, dtype=float)[..., None]
        lateral = np.asarray(lateral, dtype=float)[..., None]
        return np.asarray(self.origin) + self.u(arm) * along + self.n(arm) * lateral

    def to_arm(self, arm: int, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(along, lateral) coordinates (m) of points ``xy`` (N, 2) in ``arm``'s frame."""
        d = np.asarray(xy, dtype=float) - np.asarray(self.origin)
        return d @ self.u(arm), d @ self.n(arm)

    # ---- signal -----------------------------------------------------------------
    def phase_state(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Light state of phase A and phase B at times ``t`` (s): 0 red, 1 green, 3 yellow."""
        c = (np.asarray(t, dtype=float) + self.signal_offset) % self.cycle
        half = self.cycle / 2.0

        def one(cc):
            return np.where(cc < self.green, 1, np.where(cc < self.green + self.yellow, 3, 0))

        return one(c), one((c - half) % self.cycle)

    def arm_light(self, arm: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Vehicle light state (0 red, 1 green, 3 yellow) seen by inbound traffic of ``arm``."""
        a, b = self.phase_state(t)
        return np.where(np.asarray(arm) % 2 == 0, a, b)

    def walk_light(self, arm: np.ndarray, t: np.ndarray) -> np.ndarray:
        """True where pedestrians may start crossing the crosswalk across ``arm``.

        The crosswalk across arm ``i`` runs parallel to the other phase's traffic.
        """
        return self.arm_light(np.asarray(arm) + 1, t) == 1

    # ---- regions ------------------------------------------------------------------
    def in_roadway(self, xy: np.ndarray) -> np.ndarray:
        """True for points (N, 2) on the carriageway (arm strips or central box)."""
        xy = np.asarray(xy, dtype=float)
        d = xy - np.asarray(self.origin)
        inside = np.hypot(d[:, 0], d[:, 1]) < self.crosswalk - self.crosswalk_width / 2
        for arm in range(4):
            al, la = self.to_arm(arm, xy)
            inside |= (al > 0) & (np.abs(la) < self.half_width)
        return inside

    def on_crosswalk(self, xy: np.ndarray, tol: float = 0.5) -> np.ndarray:
        """True for points (N, 2) inside a crosswalk band (with ``tol`` m slack)."""
        out = np.zeros(len(xy), dtype=bool)
        for arm in range(4):
            al, la = self.to_arm(arm, xy)
            out |= (np.abs(al - self.crosswalk) <= self.crosswalk_width / 2 + tol) & (
                np.abs(la) <= self.half_width + tol
            )
        return out


SIND_SCENE = Scene()

#: INTERACTION-like variant: skewed arms, one wide motor lane plus a turn lane,
#: no bike lane, larger junction, higher speeds (set in the population), a
#: longer signal cycle and coordinates around (1000, 1000) like the release.
INTERACTION_SCENE = Scene(
    name="interaction",
    arm_deg=(12.0, 98.0, 195.0, 283.0),
    half_width=8.5,
    motor_lanes=(2.1, 5.9),
    bike_lane=None,
    stop_line=19.0,
    crosswalk=15.5,
    crosswalk_width=3.5,
    sidewalk=10.0,
    arm_length=75.0,
    origin=(1000.0, 1000.0),
    green=32.0,
    yellow=4.0,
    all_red=2.0,
    signal_offset=3.0,
)
