"""What a person reads (DESIGN 8 ``report/``): figures and self-contained HTML pages.

A page is built in three steps, data flowing one way:

1. data: a pure function of what was computed before (posterior, features,
   filtered runs, predictive draws) to NamedTuples of numbers and tables;
   for the calibration report :func:`endostate.report.data.report_data`;
2. sections: one function a section, data -> :class:`~endostate.report.page.Section`
   (anchor, heading, template name, a mapping of numbers, strings,
   :class:`~endostate.report.page.Table` and :class:`~endostate.report.page.Figure`;
   the figures are drawn here, :mod:`.figures`); for the report
   :data:`endostate.report.sections.REPORT_SECTIONS`;
3. templates: Jinja2 files in this package's ``templates/`` folder (package
   data) hold all the prose; :func:`~endostate.report.page.render_page` renders
   the sections into one page (HTML autoescaped, StrictUndefined) and
   :func:`~endostate.report.page.render_markdown` a summary (values
   Markdown-escaped unless marked :class:`~endostate.report.page.MarkdownText`).

Adding a section (for instance a monitored run) is one function and one template::

    # in a module of this package (or above it)
    def monitor_section(table: pd.DataFrame, target_mg: float) -> Section:
        png = figures.some_figure(...)            # bytes of a PNG
        return Section("monitor", "Monitored run", "report/monitor.html.j2",
                       {"figure": Figure(png, "removed mass over time"),
                        "table": Table(table), "target_mg": target_mg})

    {# templates/report/monitor.html.j2 #}
    {% from "macros.html.j2" import figure as show_figure, table as show_table %}
    <p>The removed mass so far against the target of {{ target_mg|num(".1f") }} mg ...</p>
    {{ show_figure(figure) }}
    {{ show_table(table) }}

then pass it to ``render_page`` with the others (or append it to the list a
page builds). Template names are relative to ``templates/``; a key the
template reads and the data lack is an error; import the macros under names
the data do not use (an imported name hides a data key of the same name). Each section gets a test: the
section is on the page, with its key numbers from the data (tests/test_report.py).

Modules:

- :mod:`.build`: :func:`build_report` (``endostate report``): inputs, data, page;
- :mod:`.data`: :func:`~endostate.report.data.report_data` and :func:`mape`;
- :mod:`.sections`: the report's sections and its summary.md;
- :mod:`.page`: Section, Table, Figure, the template environments, escaping;
- :mod:`.figures`: the matplotlib figures, as compressed PNG bytes;
- :mod:`.runs`: the filtered runs as the figures need them (:func:`filter_run`,
  :func:`view_of`, :class:`RunView`);
- :mod:`.predictive`: posterior predictive masses and energies (:func:`predictive_draws`);
- :mod:`.parameters`: the removal parameters by name from posterior or prior draws;
- :mod:`.trust`: the plain-language "what to trust" checks.
"""

from endostate.report.build import build_report
from endostate.report.data import mape
from endostate.report.page import Figure, Section, Table, render_markdown, render_page
from endostate.report.predictive import Predictive, predictive_draws
from endostate.report.runs import RunView, filter_run, view_of

__all__ = ["Figure", "Predictive", "RunView", "Section", "Table", "build_report", "filter_run",
           "mape", "predictive_draws", "render_markdown", "render_page", "view_of"]
