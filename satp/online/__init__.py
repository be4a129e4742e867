"""Online self-aware prediction (issue 19): stream frames of agent states through a trained run.

:class:`SelfAwarePredictor` (``from_run``, ``step``) and its :class:`StepResult`;
:func:`satp.online.replay.replay` streams a raw recording through it, timing
every step and drawing the scene (``satp replay``). See ``docs/online.md``.
"""

from satp.online.predictor import SelfAwarePredictor, StepResult

__all__ = ["SelfAwarePredictor", "StepResult"]
