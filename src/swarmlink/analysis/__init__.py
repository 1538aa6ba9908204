"""Analysis of field logs and run directories: the paper's communication metrics.

* :mod:`swarmlink.analysis.metrics` — timing, alg/rob/lej traffic, Table I, radio, λ2;
* :mod:`swarmlink.analysis.figures` — the paper's figures (matplotlib, PNG + PDF);
* :mod:`swarmlink.analysis.report` — :func:`analyze` (report.md/html, table1.csv,
  metrics.json, figures) and :func:`print_summary`.

``analyze``, ``print_summary`` and ``AnalysisResult`` are imported lazily so that
``import swarmlink.analysis.metrics`` does not pull in matplotlib.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from swarmlink.analysis.report import AnalysisResult, analyze, print_summary

__all__ = ["AnalysisResult", "analyze", "print_summary"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from swarmlink.analysis import report

        return getattr(report, name)
    raise AttributeError(f"module 'swarmlink.analysis' has no attribute {name!r}")
