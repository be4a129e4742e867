"""Method and variant names: the one place that spells them.

A *method* names what wrote a diagnostics table (``sa``, a baseline's
diagnostic, a floor); a *variant* tells versions of one method apart
(``default`` for everything but the SA module, whose variants name its
fusion, estimator and label, Tables II-III). Stages, the evaluator, the
report and the CLI import these names; nothing here imports anything of satp.
"""

from __future__ import annotations

#: The self-awareness module's method name and its paper variant (Table I).
SA = "sa"
SA_DEFAULT = "concat-lstm-distance"
SA_JOINT = "concat-lstm-distance-joint"
DEFAULT_VARIANT = "default"

#: SA variant parts (Sec. III-C), paper default first.
FUSIONS = ("concat", "add", "gf")
#: Beyond the paper (issue 29): ``full`` feeds the whole graph feature, the agent-frame history and
#: prediction and the agent's kinematics to one MLP (no Seq2Seq squeeze); only ``full-mlp-distance-agent-kin``.
FULL = "full"
ALL_FUSIONS = (*FUSIONS, FULL)
ESTIMATORS = ("lstm", "mlp", "conv", "none")
LABELS = ("distance", "position", "velocity")
FRAMES = ("world", "agent")
SOURCES = ("train", "val", "kfold")
#: Beyond the paper (issue 29): a *hybrid* variant of the ``full`` module estimates floor_gbt's per-step
#: estimate plus a learned correction (``residual = "floor_gbt"``); its name ends in ``-resid-gbt``. It is not
#: a pure learned module: the report labels it and counts it apart (:func:`is_hybrid`).
RESIDUALS = {"floor_gbt": "resid-gbt"}

#: The SA variants of Tables II (fusion x estimator) and III (label).
TABLE_II = frozenset(f"{f}-{e}-distance" for f in FUSIONS for e in ESTIMATORS)
TABLE_III = frozenset(f"concat-lstm-{lab}" for lab in LABELS)

#: Diagnostics methods in the order tables and the headline list them.
METHOD_ORDER = ("sa", "mu_nmap", "mu_entropy", "mc_dropout", "ensemble", "ae",
                "floor_speed", "floor_accel", "floor_path", "floor_fitted", "floor_gbt")

#: Baseline name -> the diagnostics tables it writes, in the paper's order. The names and
#: tables of ``satp.stages.baselines.REGISTRY`` (tests/contracts/test_methods.py holds them
#: equal), spelled here so that code which only needs names (the pipeline's stage table,
#: ``satp status``, the CLI's help) reads them without importing torch.
BASELINE_DIAGNOSTICS: dict[str, tuple[str, ...]] = {
    "mu": ("mu_nmap", "mu_entropy"), "mc_dropout": ("mc_dropout",), "ensemble": ("ensemble",), "ae": ("ae",)}


#: Suffix of a variant trained with one seed of a multi-seed run (``[sa] seeds = [0, 1, 2]``): the SA
#: variant ``concat-lstm-distance`` trained with seed 1 is ``concat-lstm-distance-seed1``, a baseline's
#: ``default`` variant ``seed1``. A run without ``seeds`` trains once with the run seed, unsuffixed.
SEED_PREFIX = "seed"


def with_seed(variant: str, seed: int | None) -> str:
    """The variant name of one seed's training (``None``: the unsuffixed single-seed name)."""
    if seed is None:
        return variant
    if seed < 0:
        raise ValueError(f"seed {seed}: expected an integer >= 0")
    return f"{SEED_PREFIX}{seed}" if variant == DEFAULT_VARIANT else f"{variant}-{SEED_PREFIX}{seed}"


def split_seed(variant: str) -> tuple[str, int | None]:
    """Inverse of :func:`with_seed`: ``(variant without its seed, seed or None)``."""
    head, _, tail = variant.rpartition("-")
    if not head:
        head, tail = DEFAULT_VARIANT, variant
    if tail.startswith(SEED_PREFIX) and tail[len(SEED_PREFIX):].isdigit():
        return head, int(tail[len(SEED_PREFIX):])
    return variant, None


def canonical(name: str) -> str:
    """A method name as stored (``mc-dropout`` is accepted for ``mc_dropout``)."""
    return name.strip().lower().replace("-", "_")


def variant_name(fusion: str = "concat", estimator: str = "lstm", label: str = "distance",
                 source: str = "train", joint: bool = False, frame: str = "world", kinematics: bool = False,
                 graph: bool = True, residual: str | None = None) -> str:
    """``concat-lstm-distance`` [``-agent``] [``-kin``] [``-nograph``] [``-resid-gbt``] [``-src_val`` |
    ``-src_kfold``] [``-joint``].

    ``graph=False`` (``-nograph``): the ablation of the ``full`` module with its graph feature zeroed;
    ``residual="floor_gbt"`` (``-resid-gbt``): the hybrid on top of floor_gbt (:data:`RESIDUALS`)."""
    for what, value, allowed in (("fusion", fusion, ALL_FUSIONS), ("estimator", estimator, ESTIMATORS),
                                 ("label", label, LABELS), ("frame", frame, FRAMES), ("source", source, SOURCES)):
        if value not in allowed:
            raise ValueError(f"{what} {value!r}; expected one of {allowed}")
    if frame == "agent" and label != "distance":
        raise ValueError(f"frame 'agent' needs label 'distance' (rotation invariant), got {label!r}")
    if fusion == FULL and (estimator, label, frame, kinematics) != ("mlp", "distance", "agent", True):
        raise ValueError(f"fusion {FULL!r} is only full-mlp-distance-agent-kin (estimator 'mlp', label 'distance', "
                         f"frame 'agent', kinematics true), got {estimator}/{label}/{frame}/kinematics={kinematics}")
    if not graph and fusion != FULL:
        raise ValueError(f"graph = false (the zeroed-graph ablation) needs fusion {FULL!r}, got {fusion!r}")
    if residual is not None and residual not in RESIDUALS:
        raise ValueError(f"residual {residual!r}; expected one of {list(RESIDUALS)} (or none)")
    if residual is not None and (fusion != FULL or source != "train"):
        raise ValueError(f"residual {residual!r} (the hybrid) needs fusion {FULL!r} and source 'train', got "
                         f"fusion {fusion!r}, source {source!r}")
    if joint and fusion == FULL:
        raise ValueError(f"fusion {FULL!r} has no joint (single-stage) variant")
    name = f"{fusion}-{estimator}-{label}"
    name += "-agent" if frame == "agent" else ""
    name += "-kin" if kinematics else ""
    name += "" if graph else "-nograph"
    name += f"-{RESIDUALS[residual]}" if residual is not None else ""
    if source != "train":
        name += f"-src_{source}"
    return name + ("-joint" if joint else "")


def parse_variant(variant: str) -> dict:
    """Inverse of :func:`variant_name` -> {fusion, estimator, label, source, joint, frame, kinematics, graph,
    residual (None or a :data:`RESIDUALS` key), seed}.

    A seed suffix (:func:`with_seed`) is accepted and returned as ``seed`` (``None`` without one)."""
    variant, seed = split_seed(variant)
    parts = variant.split("-")
    if len(parts) < 3:
        raise ValueError(f"SA variant {variant!r}: expected <fusion>-<estimator>-<label>[-src_X][-joint]")
    out = {"fusion": parts[0], "estimator": parts[1], "label": parts[2], "source": "train", "joint": False,
           "frame": "world", "kinematics": False, "graph": True, "residual": None, "seed": seed}
    rest = parts[3:]
    suffix = {v: k for k, v in RESIDUALS.items()}
    for i in range(len(rest) - 1):  # the two-part residual suffix, e.g. "resid-gbt"
        if f"{rest[i]}-{rest[i + 1]}" in suffix:
            out["residual"] = suffix[f"{rest[i]}-{rest[i + 1]}"]
            rest = rest[:i] + rest[i + 2:]
            break
    for p in rest:
        if p == "joint":
            out["joint"] = True
        elif p == "agent":
            out["frame"] = "agent"
        elif p == "kin":
            out["kinematics"] = True
        elif p == "nograph":
            out["graph"] = False
        elif p.startswith("src_"):
            out["source"] = p[4:]
        else:
            raise ValueError(f"SA variant {variant!r}: unknown suffix {p!r}")
    return out


def is_hybrid(variant: str) -> bool:
    """True for an SA variant that learns a residual on top of a fitted floor (``-resid-gbt``): a hybrid,
    not a pure learned module. False for any other name (a baseline's ``default`` or ``seed1`` included)."""
    try:
        return parse_variant(variant)["residual"] is not None
    except ValueError:
        return False
