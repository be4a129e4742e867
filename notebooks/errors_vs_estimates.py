# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # True errors against the self-awareness module's estimated errors
#
# Opens a run with DuckDB (`satp.query.connect`), joins the self-awareness
# module's diagnostics with the predictor's trajectories they diagnose, and
# looks at how well the estimated error (m) follows the true error (m): per
# agent (FDE), per future step (0.5 s each), per agent group, and as cutoff
# curves (the paper's Fig. 4).
#
# Set `SATP_RUN` to a pipeline out dir, a run dir or a data dir
# (default `runs/demo`, what `satp demo` writes). `SATP_SA_VARIANT` picks the
# module variant (default: `concat-lstm-distance` if present). The figures are
# saved as PNG in `SATP_NOTEBOOK_OUT` (default `reports/notebook`, relative to
# the working folder) and shown inline when run in Jupyter.

# %%
import os
from pathlib import Path

import matplotlib

if not os.environ.get("MPLBACKEND"):
    matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from satp.eval.metrics import cutoff_curve, sas
from satp.query import connect

RUN = Path(os.environ.get("SATP_RUN", "runs/demo"))
OUT = Path(os.environ.get("SATP_NOTEBOOK_OUT") or "reports/notebook")
con = connect(RUN)
print("views:", [r[0] for r in con.execute("SELECT view_name FROM duckdb_views() WHERE NOT internal").fetchall()])

# %%
variants = [r[0] for r in con.execute(
    "SELECT DISTINCT variant FROM diagnostics WHERE method = 'sa' ORDER BY 1").fetchall()]
SA = os.environ.get("SATP_SA_VARIANT") or ("concat-lstm-distance" if "concat-lstm-distance" in variants else variants[0])
print("self-awareness variants:", variants, "-> using", SA)

# %% [markdown]
# ## One row per test agent and step: true error and estimate

# %%
steps = con.execute(
    """
    SELECT p.dataset, p.record, p.sample_id, p.slot, p.agent_group, p.step,
           p.err, d.est, p.ade, p.fde, d.score_ade, d.score_fde
    FROM predictions p
    JOIN diagnostics d
      ON d.pred_method = p.method AND d.pred_variant = p.variant
     AND d.sample_id = p.sample_id AND d.slot = p.slot AND d.step = p.step
    WHERE d.method = 'sa' AND d.variant = ? AND p.split = 'test'
    ORDER BY p.sample_id, p.slot, p.step
    """,
    [SA],
).df()
agents = steps[steps["step"] == 1].reset_index(drop=True)
print(f"{len(agents)} test agents, {len(steps)} agent-steps")

# %% [markdown]
# ## Summary: SAS and rank correlation per dataset

# %%
def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (ordinal ranks; ties broken by position)."""
    ra = np.argsort(np.argsort(a, kind="stable"), kind="stable").astype(float)
    rb = np.argsort(np.argsort(b, kind="stable"), kind="stable").astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


summary = {}
for ds, g in agents.groupby("dataset"):
    summary[ds] = {
        "n": len(g),
        "sas_ade": sas(g["ade"].to_numpy(), g["score_ade"].to_numpy()),
        "sas_fde": sas(g["fde"].to_numpy(), g["score_fde"].to_numpy()),
        "spearman_fde": spearman(g["fde"].to_numpy(), g["score_fde"].to_numpy()),
        "mean_fde_m": float(g["fde"].mean()),
        "mean_est_fde_m": float(g["score_fde"].mean()),
    }
for ds, s in summary.items():
    print(ds, {k: round(v, 3) if isinstance(v, float) else v for k, v in s.items()})

# %% [markdown]
# ## True FDE against estimated FDE, per agent

# %% [markdown]
# The axes stop at the 99th percentile of each quantity (`SCATTER_Q`; numpy's
# "lower" method, an observed value, so a single outlier never sets the limit),
# so a few outliers do not squeeze the bulk into a corner; the points beyond are
# counted in the title, not dropped from any number above.

# %%
SCATTER_Q = 0.99
x_lim = float(np.quantile(agents["score_fde"], SCATTER_Q, method="lower")) * 1.05
y_lim = float(np.quantile(agents["fde"], SCATTER_Q, method="lower")) * 1.05
n_out = int(((agents["score_fde"] > x_lim) | (agents["fde"] > y_lim)).sum())
fig, ax = plt.subplots(figsize=(6, 5.5))
for ds, g in agents.groupby("dataset"):
    ax.scatter(g["score_fde"], g["fde"], s=10, alpha=0.6, label=f"{ds} (n = {len(g)})")
hi = max(x_lim, y_lim)
ax.plot([0, hi], [0, hi], color="0.4", ls="--", lw=1, label="estimate = truth")
ax.set_xlim(0, x_lim)
ax.set_ylim(0, y_lim)
ax.set_xlabel("estimated FDE (m)")
ax.set_ylabel("true FDE (m)")
ax.set_title(f"True vs estimated FDE - sa [{SA}]\n{n_out} of {len(agents)} agents beyond the "
             f"{100 * SCATTER_Q:g}th percentile, off the axes")
ax.legend()
OUT.mkdir(parents=True, exist_ok=True)
fig.savefig(OUT / "fde_scatter.png", dpi=90)
scatter_limits = (ax.get_xlim(), ax.get_ylim())

# %% [markdown]
# ## Mean true and estimated error per future step and agent group

# %%
per_step = steps.groupby(["agent_group", "step"], as_index=False).agg(err=("err", "mean"), est=("est", "mean"))
fig, ax = plt.subplots(figsize=(7, 4.5))
for i, (grp, g) in enumerate(per_step.groupby("agent_group")):
    c = f"C{i}"
    ax.plot(g["step"] * 0.5, g["err"], color=c, marker="o", label=f"{grp}: true")
    ax.plot(g["step"] * 0.5, g["est"], color=c, marker="x", ls="--", label=f"{grp}: estimated")
ax.set_xlabel("future horizon (s)")
ax.set_ylabel("mean error (m)")
ax.set_title("Error grows with the horizon: true (solid) and estimated (dashed)")
ax.legend(fontsize=7, ncol=2)
fig.savefig(OUT / "error_per_step.png", dpi=90)

# %% [markdown]
# ## Cutoff curves for FDE per dataset (Fig. 4)

# %%
fig, axes = plt.subplots(1, agents["dataset"].nunique(), figsize=(6 * agents["dataset"].nunique(), 4.2), squeeze=False)
curves = {}
for ax, (ds, g) in zip(axes[0], agents.groupby("dataset")):
    e, s = g["fde"].to_numpy(), g["score_fde"].to_numpy()
    fr, c = cutoff_curve(e, s)
    _, opt = cutoff_curve(e, e)
    curves[ds] = (fr, c, opt)
    ax.plot(fr, c, color="red", label="self-awareness")
    ax.plot(fr, opt, color="0.3", ls="--", label="optimal")
    ax.axhline(e.mean(), color="0.6", ls=":", label="random")
    ax.set_xlabel("fraction of agents removed")
    ax.set_ylabel("mean FDE of the rest (m)")
    ax.set_title(f"{ds}: SAS = {summary[ds]['sas_fde']:.3f}")
    ax.legend()
fig.savefig(OUT / "cutoff_fde.png", dpi=90)
print(f"figures saved in {OUT}")

# %%
con.close()
