"""Agent type enum, raw-label mapping and the paper's Table VI agent groups.

The canonical ``agent_type`` is a string enum with an ``unknown`` member; the
label exactly as the raw file had it is kept beside it in ``raw_agent_type``
(the pattern of av2's motion-forecasting data schema).
"""

from __future__ import annotations

from enum import Enum


class AgentType(str, Enum):
    CAR = "car"
    TRUCK = "truck"
    BUS = "bus"
    MOTORCYCLE = "motorcycle"
    BICYCLE = "bicycle"
    TRICYCLE = "tricycle"
    PEDESTRIAN = "pedestrian"
    # INTERACTION labels: ``truck_bus`` and the mixed ``pedestrian/bicycle``.
    TRUCK_BUS = "truck_bus"
    PEDESTRIAN_BICYCLE = "pedestrian_bicycle"
    UNKNOWN = "unknown"


class AgentGroup(str, Enum):
    """The paper's Table VI groups."""

    SMALL_VEHICLE = "small_vehicle"
    BIG_VEHICLE = "big_vehicle"
    PEDESTRIAN = "pedestrian"
    TWO_WHEELER = "two_wheeler"
    UNKNOWN = "unknown"


AGENT_TYPES: list[str] = [a.value for a in AgentType]
AGENT_GROUPS: list[str] = [g.value for g in AgentGroup]

#: Raw label (lower-cased, stripped) -> canonical agent type. Labels not listed
#: map to ``unknown`` (counted as a repair in the ingest report).
RAW_TO_TYPE: dict[str, str] = {
    "car": "car",
    "truck": "truck",
    "bus": "bus",
    "motorcycle": "motorcycle",
    "bicycle": "bicycle",
    "tricycle": "tricycle",
    "pedestrian": "pedestrian",
    "truck_bus": "truck_bus",
    "pedestrian/bicycle": "pedestrian_bicycle",
}

#: Canonical agent type -> Table VI group. INTERACTION's ``pedestrian/bicycle``
#: cannot tell walkers from cyclists; it goes to ``pedestrian`` (the group of
#: the vulnerable road users that move on crosswalks at low speed).
TYPE_TO_GROUP: dict[str, str] = {
    "car": "small_vehicle",
    "truck": "big_vehicle",
    "bus": "big_vehicle",
    "truck_bus": "big_vehicle",
    "motorcycle": "two_wheeler",
    "bicycle": "two_wheeler",
    "tricycle": "two_wheeler",
    "pedestrian": "pedestrian",
    "pedestrian_bicycle": "pedestrian",
    "unknown": "unknown",
}
