"""Wrappers that turn a trained predictor into an uncertainty estimator, in torch-uncertainty's style.

``set_mc_dropout`` switches a trained model to MC-dropout inference; the deep
ensemble is a list of independently trained predictors
(:mod:`satp.stages.baselines.ensemble`).
"""

from __future__ import annotations

from torch import nn




def set_mc_dropout(model: nn.Module, rate: float) -> list[nn.Dropout]:
    """Eval mode (BatchNorm frozen); every Dropout trained with p > 0 goes to train mode at ``rate``.

    Dropouts trained with p = 0 (GripConfig.graph_dropout = 0: the graph blocks) stay off. Returns the active ones.
    """
    model.eval()
    drops = [m for m in model.modules() if isinstance(m, nn.Dropout) and m.p > 0]
    for m in drops:
        m.p = float(rate)
        m.train()
    return drops
