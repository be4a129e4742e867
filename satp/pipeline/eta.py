"""How far ``satp run`` has got and how long the rest should take (the line each stage starts with).

Every stage a run executes records its wall time in ``DIR/manifests/durations.json``
(``{stage: seconds}``, the latest run's; kept when a stage is cleared, so a re-run
knows how long it took last time; a stage manifest's own ``seconds`` fills in for
runs older than this file). When a stage starts, the runner logs::

    [sa] running: train the self-awareness module (stage 7 of 12, 4 min 10 s elapsed, about 3 min 5 s left)

*About N left* sums the recorded durations of this stage and of every later stage
that will run: one forced, without a done manifest, or downstream of a stage that
runs now (its key changes with its inputs'). A stage whose parameters alone changed
is found only when the run reaches it, so the estimate can be short by that stage.
Stages never timed in this folder are counted, not guessed (``+ 2 stages never timed
here``); the first run of a folder has no estimate. Within a stage, its progress bars
show the stage's own rate and remaining time (training: per epoch).
"""

from __future__ import annotations

from pathlib import Path

from satp.io import read_json, write_json

DURATIONS = "durations.json"


def read_durations(man_dir: Path) -> dict[str, float]:
    """{stage: seconds} of the stages timed in this out folder (durations.json, else the manifests' seconds)."""
    out: dict[str, float] = {}
    for p in sorted(man_dir.glob("*.json")):
        if p.name == DURATIONS:
            continue
        try:
            secs = read_json(p).get("seconds")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(secs, (int, float)):
            out[p.stem] = float(secs)
    try:
        out.update({k: float(v) for k, v in read_json(man_dir / DURATIONS).items() if isinstance(v, (int, float))})
    except (OSError, ValueError, AttributeError):
        pass
    return out


def record_duration(man_dir: Path, durations: dict[str, float], stage: str, seconds: float) -> None:
    """Remember ``stage`` took ``seconds`` (in ``durations`` and in durations.json); a failed write is ignored."""
    durations[stage] = round(float(seconds), 3)
    try:
        write_json(man_dir / DURATIONS, dict(sorted(durations.items())))
    except OSError:
        pass  # a full disk: the estimate is a convenience, the stage's own outputs matter


def clock(seconds: float) -> str:
    """12 s, 3 min 5 s, 1 h 2 min."""
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {s % 3600 // 60} min"


def progress_text(k: int, n: int, elapsed: float, todo: list[str], durations: dict[str, float]) -> str:
    """'stage k of n, E elapsed, about R left[ + m stages never timed here]' for the stages ``todo``
    (this one first) that remain to run."""
    known = [durations[s] for s in todo if s in durations]
    unknown = len(todo) - len(known)
    text = f"stage {k} of {n}, {clock(elapsed)} elapsed"
    if not known:
        return text + ", no estimate yet (this folder has not timed these stages)"
    more = f" + {unknown} stage{'s' if unknown > 1 else ''} never timed here" if unknown else ""
    return text + f", about {clock(sum(known))} left{more}"


__all__ = ["DURATIONS", "read_durations", "record_duration", "clock", "progress_text"]
