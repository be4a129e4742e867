"""The frozen models of a run behind one call: a batch in, trajectories and a per-step diagnostic out.

``load_method(RUN_DIR, method, variant, device)`` returns a :class:`Method`
whose ``fn(batch)`` runs on the batch's ``target`` slots (the agents the online
predictor reports) and returns ``pred_rel`` (N, T_f, 2) metres relative to each
agent's last observed position, ``idx`` (N,) flat slot index and ``est``
(N, T_f) or None: exactly the ``est`` column the batch pipeline writes to
``RUN_DIR/diagnostics/<method>__<variant>.parquet``:

============  ==============================  ==================================================
method        trajectory (predictions table)  est (diagnostics table)
============  ==============================  ==================================================
sa            predictor/default               the SA module's per-step error estimate, m
              (joint variants: joint/default) (:func:`satp.models.sa.step_estimates`)
predictor     predictor/default               None
mu_nmap       mu/default                      negative max maneuver probability, every step
mu_entropy    mu/default                      probability-weighted Gaussian entropy per step
mc_dropout    mc_dropout/default              entropy of the dropout samples per step
ensemble      ensemble/default                entropy of the members per step
ae            predictor/default               history reconstruction error (m), every step
============  ==============================  ==================================================

Self-awareness uses :func:`satp.engine.frozen.load_predictor` / ``load_sa`` and
:func:`satp.engine.runners.predict_with_sa`; a baseline its registry entry's runner and
``tables`` (:mod:`satp.stages.baselines`: the batch pipeline's own inference code), so a
new baseline is served online without a change here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from satp.contracts.methods import SA_DEFAULT, canonical, parse_variant
from satp.engine.frozen import load_joint_adapter, load_predictor, load_sa
from satp.engine.runners import frozen_predictor, inference_plan, predict_with_sa, refuse_hybrid
from satp.models.sa import step_estimates
from satp.stages.baselines import DIAG_METHODS, REGISTRY, baseline, load_runner

#: Methods served online: the SA module, the bare predictor and every baseline diagnostic.
METHODS = ("sa", "predictor", *(m for m in DIAG_METHODS if m not in REGISTRY or m in REGISTRY[m].diagnostics))


@dataclass
class Method:
    """A loaded method: ``fn(batch) -> {pred_rel, idx, est}``; names of its tables (see the module docstring)."""

    method: str
    variant: str
    pred_method: str
    fn: Callable[[dict], dict]
    has_est: bool


def canonical_method(method: str) -> str:
    m = canonical(method)
    if m == "mu":
        m = "mu_entropy"
    if m not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {list(METHODS)}")
    return m


def sa_method(adapter, module, variant: str, pred_method: str = "predictor") -> Method:
    """The ``sa`` method of a frozen predictor ``adapter`` and SA ``module`` (through their inference plan)."""
    label = module.cfg.label
    plan = inference_plan(adapter, module)

    def fn(batch: dict) -> dict:
        with torch.inference_mode():
            out, raw = predict_with_sa(adapter, module, batch, "target", plan)
            return {"pred_rel": out.pred_rel, "idx": out.idx, "est": step_estimates(raw, label)}

    return Method("sa", variant, pred_method, fn, True)


def load_method(run_dir: str | Path, method: str = "sa", variant: str | None = None, device: str = "auto") -> Method:
    """Load ``method`` (and SA ``variant``, default the paper's) from RUN_DIR once, frozen, in eval mode."""
    m = canonical_method(method)
    if m == "sa":
        variant = variant or SA_DEFAULT
        joint = parse_variant(variant)["joint"]
        adapter, _ = load_joint_adapter(run_dir, device, variant) if joint else load_predictor(run_dir, device)
        module = load_sa(run_dir, variant, device)
        refuse_hybrid(module, variant)
        return sa_method(adapter, module, variant, "joint" if joint else "predictor")
    if variant not in (None, "default"):
        raise ValueError(f"method {m} has no variants (got variant {variant!r}); variants are for method sa")
    if m == "predictor":
        predictor = frozen_predictor(load_predictor(run_dir, device)[0])

        def fn_p(batch: dict) -> dict:
            with torch.inference_mode():
                out = predictor.predict(batch, "target")
            return {"pred_rel": out.pred_rel, "idx": out.idx, "est": None}

        return Method("predictor", "default", "predictor", fn_p, False)
    spec = baseline(m)
    runner = load_runner(run_dir, spec.name, device)
    pred_method = "predictor" if not spec.predictions else spec.name

    def fn_b(batch: dict) -> dict:
        with torch.inference_mode():
            out = runner.fn(batch, "target")
        r = {k: v.detach().cpu().double().numpy() for k, v in out.items() if k not in ("pred_rel", "idx")}
        est = spec.tables(r, out["pred_rel"].shape[1])[m][0]  # exactly the est the diagnostics table holds
        return {"pred_rel": out["pred_rel"], "idx": out["idx"], "est": torch.from_numpy(est)}

    return Method(m, "default", pred_method, fn_b, True)
