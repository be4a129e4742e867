"""HTML reports of a run: Tables I-VI beside the paper's, Fig. 4/5-like figures, efficiency.

Entry point: :func:`build_report` (``satp report RUN_DIR --out reports/NAME``).
"""

from satp.report.build import build_report

__all__ = ["build_report"]
