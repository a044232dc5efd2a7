"""Tables (CSV), figures and ``report.md`` of ``ceda reproduce``, from cached job results.

Every number in ``report.md`` and in a figure is also in one of the CSV files beside it;
nothing is typed by hand except the paper's reported values (:data:`PAPER`, quoted from
SPEC §7 and the paper's §5 text), which are kept apart and labelled as the paper's.

One module per section of the report (``training`` draws sections 1 and 2); the shared
summaries, formats, markdown/CSV tables and the figure hook live in ``common``;
``writer.write_report`` runs the sections in order.
"""

from ceda.experiments.report.common import PAPER, Report, records_of
from ceda.experiments.report.writer import write_report

__all__ = ["PAPER", "Report", "records_of", "write_report"]
