"""Variant names with a seed suffix (multi-seed runs) round-trip."""

import pytest

from satp.contracts.methods import DEFAULT_VARIANT, parse_variant, split_seed, with_seed


@pytest.mark.parametrize("variant,seed,name", [
    ("concat-lstm-distance", None, "concat-lstm-distance"),
    ("concat-lstm-distance", 0, "concat-lstm-distance-seed0"),
    ("concat-lstm-distance-agent-kin", 2, "concat-lstm-distance-agent-kin-seed2"),
    (DEFAULT_VARIANT, None, "default"),
    (DEFAULT_VARIANT, 1, "seed1"),
    (DEFAULT_VARIANT, 12, "seed12"),
])
def test_with_seed_and_split_seed_round_trip(variant, seed, name):
    assert with_seed(variant, seed) == name
    assert split_seed(name) == (variant, seed)


@pytest.mark.parametrize("name", ["concat-lstm-distance-src_val", "seedless", "concat-lstm-seedx", "default"])
def test_names_without_a_seed_are_left_whole(name):
    assert split_seed(name) == (name, None)


def test_parse_variant_reads_the_seed():
    assert parse_variant("concat-lstm-distance-agent-seed3")["seed"] == 3
    assert parse_variant("concat-lstm-distance-agent")["seed"] is None
    assert parse_variant("concat-lstm-distance-agent-seed3")["frame"] == "agent"


def test_negative_seed_is_refused():
    with pytest.raises(ValueError, match="seed -1"):
        with_seed("default", -1)


def test_baseline_names_are_the_registry_s():
    """The torch-free list of baselines (pipeline stages, status, CLI help) is the registry's, in its order."""
    from satp.contracts.methods import BASELINE_DIAGNOSTICS
    from satp.stages.baselines import REGISTRY

    assert list(BASELINE_DIAGNOSTICS) == list(REGISTRY)
    assert BASELINE_DIAGNOSTICS == {n: b.diagnostics for n, b in REGISTRY.items()}
