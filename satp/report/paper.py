"""The paper's own values for Tables I-VI (paper, on its data).

Typed from Shao, Li, Wang, "Self-Aware Trajectory Prediction for Safe
Autonomous Driving", Sec. V (``/work/shared/paper/self-aware-trajectory-
prediction.md``). They were measured on the real SinD test records and the
INTERACTION TC_BGR_Intersection_VA set (column "VA") with the authors' code and
hardware (RTX 2080 SUPER); they are shown beside this toolkit's numbers for
reference only and are never compared numerically. AUCOC in metres, time in ms
per frame. ``None`` = "-" in the paper. Table V, moment 5, SinD is typed as
printed (its AUCOC / optimal repeat moment 4's, which looks like a typo in the
paper).
"""

from __future__ import annotations

LABEL = "Paper, on its data"

#: The paper's column names for this toolkit's dataset names.
DATASETS = {"sind": "SinD", "interaction": "VA"}
#: Column order of every paper table: (dataset, error kind).
COLUMNS = (("SinD", "ade"), ("SinD", "fde"), ("VA", "ade"), ("VA", "fde"))

#: Table I: method -> ((AUCOC, SAS) for each of COLUMNS, total parameters, ms/frame).
TABLE_I = {
    "mu_nmap": (((0.129, 0.698), (0.280, 0.688), (0.381, 0.535), (0.862, 0.520)), 572966, 23.69),
    "mu_entropy": (((0.111, 0.766), (0.261, 0.720), (0.305, 0.683), (0.709, 0.648)), 572966, 23.69),
    "mc_dropout": (((0.088, 0.869), (0.189, 0.856), (0.334, 0.686), (0.742, 0.656)), 496302, 36.74),
    "ensemble": (((0.062, 0.893), (0.142, 0.862), (0.252, 0.737), (0.579, 0.704)), 2481510, 36.75),
    "ae": (((0.083, 0.826), (0.179, 0.813), (0.283, 0.686), (0.636, 0.666)), 615545, 11.31),
    "sa": (((0.061, 0.919), (0.130, 0.908), (0.245, 0.763), (0.552, 0.738)), 615645, 10.66),
}

#: Table II: (fusion, estimator) -> SAS for each of COLUMNS. Paper "GF" = gf, "-" = none.
TABLE_II = {
    ("gf", "none"): (0.886, 0.876, 0.744, 0.724),
    ("gf", "mlp"): (0.901, 0.891, 0.747, 0.723),
    ("gf", "conv"): (0.903, 0.893, 0.754, 0.728),
    ("gf", "lstm"): (0.902, 0.890, 0.752, 0.725),
    ("add", "mlp"): (0.886, 0.874, 0.750, 0.726),
    ("add", "conv"): (0.887, 0.875, 0.750, 0.722),
    ("add", "lstm"): (0.896, 0.884, 0.763, 0.738),
    ("concat", "mlp"): (0.889, 0.879, 0.745, 0.718),
    ("concat", "conv"): (0.899, 0.889, 0.755, 0.728),
    ("concat", "lstm"): (0.919, 0.908, 0.763, 0.738),
}

#: Table III: error label -> SAS for each of COLUMNS.
TABLE_III = {
    "velocity": (0.814, 0.773, 0.707, 0.670),
    "position": (0.837, 0.785, 0.721, 0.699),
    "distance": (0.919, 0.908, 0.763, 0.738),
}

#: Table IV: training process -> (AUCOC, SAS) for each of COLUMNS.
#: "joint" = the paper's "weighting" row (L = L_tp + 0.1 L_sa); "sa" = two-stage (ours).
TABLE_IV = {
    "joint": ((0.065, 0.916), (0.138, 0.904), (0.255, 0.762), (0.579, 0.735)),
    "sa": ((0.061, 0.919), (0.130, 0.908), (0.245, 0.763), (0.552, 0.738)),
}

#: Table V: future step (0.5 s each) -> {paper dataset: (AUCOC_random, AUCOC_sa, AUCOC_optimal, SAS)}.
TABLE_V = {
    1: {"SinD": (0.040, 0.013, 0.008, 0.819), "VA": (0.069, 0.036, 0.021, 0.695)},
    2: {"SinD": (0.099, 0.024, 0.017, 0.918), "VA": (0.198, 0.088, 0.052, 0.757)},
    3: {"SinD": (0.184, 0.043, 0.030, 0.920), "VA": (0.389, 0.158, 0.089, 0.772)},
    4: {"SinD": (0.294, 0.066, 0.046, 0.918), "VA": (0.645, 0.255, 0.135, 0.765)},
    5: {"SinD": (0.427, 0.066, 0.046, 0.914), "VA": (0.973, 0.385, 0.192, 0.753)},
    6: {"SinD": (0.580, 0.130, 0.084, 0.908), "VA": (1.372, 0.552, 0.261, 0.738)},
}

#: Table VI: agent group -> SAS for each of COLUMNS (None = "-").
TABLE_VI = {
    "small_vehicle": (0.916, 0.901, 0.762, 0.737),
    "big_vehicle": (0.973, 0.977, 0.775, 0.769),
    "pedestrian": (0.799, 0.772, None, None),
    "two_wheeler": (0.878, 0.866, None, None),
}
