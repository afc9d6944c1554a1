"""`mpx report`: one self-contained HTML page per checkpoint — artifact sizes, pose-space drift against
the float reference with budget verdicts, latency per stage, a skeleton player and the model card."""

from mobileposer_export.report.build import build_report

__all__ = ["build_report"]
