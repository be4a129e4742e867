"""satp: self-aware trajectory prediction.

A GRIP++-style graph trajectory predictor (stage 1) plus a separate, light
self-awareness module trained on the frozen predictor's graph features and
predicted trajectories (stage 2), which estimates the predictor's own error at
every future step (Shao, Li, Wang: "Self-Aware Trajectory Prediction for Safe
Autonomous Driving").
"""

__version__ = "0.1.0"
