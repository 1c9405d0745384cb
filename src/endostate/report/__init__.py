"""What a person reads (DESIGN 8 ``report/``): figures and self-contained HTML pages.

- :mod:`.build`: :func:`build_report` (``endostate report``), the calibration report;
- :mod:`.figures`: the matplotlib figures, as compressed PNG bytes;
- :mod:`.page`: sections, tables, embedded figures, the HTML and Markdown;
- :mod:`.parameters`: the removal parameters by name from posterior or prior draws;
- :mod:`.trust`: the plain-language "what to trust" checks.
"""

from endostate.report.build import build_report

__all__ = ["build_report"]
