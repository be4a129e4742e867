"""Evaluation of guarantees and alarms: conformal error bounds and failure-detection metrics."""
