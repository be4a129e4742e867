"""HTML reports of a run: Tables I-VI beside the paper's, Fig. 4/5-like figures, efficiency.

Entry point: :func:`build_report` (``satp report RUN_DIR --out reports/NAME``).

``build_report`` is imported on first use (PEP 562), so the Markdown results (:mod:`satp.report.markdown`,
``satp report RUN_DIR --markdown FILE``) and the other table-only modules of the package load no matplotlib.
"""

__all__ = ["build_report"]


def __getattr__(name: str):
    if name == "build_report":
        from satp.report.build import build_report

        return build_report
    raise AttributeError(f"module 'satp.report' has no attribute {name!r}")
