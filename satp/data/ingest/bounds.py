"""Plausibility bounds and time steps of the raw track files, per dataset (the one place they are set).

A row of a raw track file outside these bounds is rejected, counted under
``out_of_bounds_<column>`` (see the policy table in :mod:`satp.data.ingest.base`).
The bounds separate corrupt values (a broken export, a unit or column mix-up,
``1e308``) from real traffic, not fast agents from slow ones: each is far above
anything a road user at these sites does, so no real row is lost, and small
enough that nothing downstream can overflow (squared distances, sums over a
scene and float32 window tensors stay finite and precise).

Positions (``|x|``, ``|y|`` <= ``xy_max_m``). Both datasets give positions in
metres in a local ground frame of the site: SinD's origin is at the
intersection (every published record lies within +-100 m of it), INTERACTION's
map frames carry offsets of about 1,000 m (``DR_DEU_Roundabout_OF``: x, y in
960..1,070 m). 100 km is 100 times the largest published coordinate; it still
keeps float32 offsets within a scene exact to ~1 cm. A copy re-projected to
UTM (northings ~4e6 m) is rejected, loudly: every row is counted.

Speeds (``sqrt(vx^2 + vy^2)`` and each of ``|vx|``, ``|vy|`` <= ``speed_max_mps``).
SinD is urban signalised intersections (limits 40-60 km/h, fastest agents
~20 m/s); INTERACTION adds highway merges (``DR_CHN_Merging_ZS``,
``DR_DEU_Merging_MT``, < 40 m/s). 100 m/s = 360 km/h is beyond any road vehicle.

Accelerations (``|ax|``, ``|ay|`` <= ``accel_max_mps2``, SinD files only;
INTERACTION has no acceleration columns). Tyre-road friction limits braking and
cornering of road users to about 1 g (9.8 m/s^2); SinD's accelerations are
derivatives of smoothed tracks and reach ~15 m/s^2 at track ends. 100 m/s^2
(~10 g) leaves that noise alone and rejects garbage. The columns are checked,
not kept (the canonical tracks have no accelerations).

Dimensions (``length`` in (0, ``length_max_m``], ``width`` in (0,
``width_max_m``]). The longest road vehicles at these sites are articulated
buses and truck-trailers (18-25.25 m, the EU's longest combination): 30 m; the
widest are legal trucks and buses (2.55-2.6 m) and oversized loads (< 5 m): 10 m
leaves room for loose bounding boxes. A length or width of 0 or below is no
agent. SinD's and INTERACTION's boxes are <= 12 m x 2.6 m in every published
file. Pedestrian files have no dimensions (null, not checked).

Frames (``|frame_id|`` <= ``frame_max``). Recordings last minutes (SinD ~15-20
min = 9,000-12,000 frames, INTERACTION < 1 h); 10 million frames (11.6 days at
10 Hz) keeps times, ``t * hz`` grid indices and int64 arithmetic exact.

Time step. SinD's tracks are every third frame of its 29.97 fps video:
nominal step = 3000 / 29.97 ms = 100.1001... ms, timestamp_ms = frame_id * step (e.g.
frame 412 -> 41241.2412... ms in Chongqing 6_22_NR_1). INTERACTION is 10 Hz:
timestamp_ms = frame_id * 100 (frames start at 1 -> 100 ms). A file's timestamps are data, not a
formula (issue 34): re-exports round or re-time them (a SinD-format file stepping exactly 100 ms),
recordings jitter and drop frames. So each track file's own time line, timestamp ~ offset + frame_id x
step, is inferred from its rows (:func:`satp.data.ingest.tracks.time_line`; the step is reported as
``step_ms`` beside ``nominal_step_ms`` in the ingest report, and a step more than 0.5 % off the nominal
one is said on the terminal), and a row is rejected only when it cannot be placed on it: its timestamp
is more than ``step_tol`` = 0.5 of the file's step away from its frame's time, i.e. nearer another
frame's time than its own (``timestamp_frame_mismatch``), or it does not come after every earlier frame of
its track (``timestamp_not_monotonic``). Jitter up to +-0.5 step (50 ms at 10 Hz, 1 m at 20 m/s, far
beyond the tracks' position noise) is kept as recorded; the resampler interpolates on these times. The
nominal step is used only when the data give no believable step (outside [0.5, 2] x nominal: too few
rows, time running backwards throughout).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Bounds:
    """Plausibility bounds of one dataset's raw track rows (metres, seconds, milliseconds)."""

    xy_max_m: float
    speed_max_mps: float
    accel_max_mps2: float
    length_max_m: float
    width_max_m: float
    frame_max: int
    step_ms: float
    step_tol: float  # allowed |timestamp_ms - (offset + frame_id * step)|, in the file's own steps


#: SinD track step: every third frame of the 29.97 fps video (ms).
SIND_STEP_MS = 3000.0 / 29.97
#: INTERACTION track step: 10 Hz (ms).
INTERACTION_STEP_MS = 100.0

BOUNDS: dict[str, Bounds] = {
    "sind": Bounds(xy_max_m=1e5, speed_max_mps=100.0, accel_max_mps2=100.0, length_max_m=30.0, width_max_m=10.0,
                   frame_max=10_000_000, step_ms=SIND_STEP_MS, step_tol=0.5),
    "interaction": Bounds(xy_max_m=1e5, speed_max_mps=100.0, accel_max_mps2=100.0, length_max_m=30.0,
                          width_max_m=10.0, frame_max=10_000_000, step_ms=INTERACTION_STEP_MS, step_tol=0.5),
}


def bounds(dataset: str) -> Bounds:
    """The bounds of ``dataset`` ('sind' or 'interaction')."""
    try:
        return BOUNDS[dataset]
    except KeyError:
        raise ValueError(f"no plausibility bounds for dataset {dataset!r}; known: {sorted(BOUNDS)}") from None
