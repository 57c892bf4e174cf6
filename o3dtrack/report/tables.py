"""Tables as the benchmarks and the demo print them, and as the results pages show them."""

from __future__ import annotations

from dataclasses import asdict, dataclass


def text_table(header, rows):
    """A table of ``rows`` (lists of values) under ``header``, in aligned columns: the first
    left-aligned, the others right-aligned, a rule of dashes under the header."""
    widths = [max(len(str(r[i])) for r in [header] + rows) for i in range(len(header))]

    def line(row):
        return "  ".join(str(v).ljust(w) if i == 0 else str(v).rjust(w)
                         for i, (v, w) in enumerate(zip(row, widths)))

    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def markdown_table(header, rows):
    """The same table in Markdown, the first column left-aligned and the others right-aligned."""
    def line(row):
        return "| " + " | ".join(str(v).replace("|", "\\|") for v in row) + " |"

    rule = "|" + "|".join([":---"] + ["---:"] * (len(header) - 1)) + "|"
    return "\n".join([line(header), rule] + [line(r) for r in rows])


@dataclass
class Table:
    """A measured table: what a results page shows, and what a command prints.

    Attributes
    ----------
    name : str
        What it is, for the results pages (``table3``, ``calibration``, ...).
    title : str
    header : list of str
    rows : list of list
        The cells, as printed.
    note : str
        What the reader needs to read it (how it was measured), or "".
    """

    name: str
    title: str
    header: list
    rows: list
    note: str = ""

    def text(self):
        return text_table(self.header, self.rows)

    def markdown(self):
        return markdown_table(self.header, self.rows)

    def to_dict(self):
        return asdict(self)

    @classmethod
    def from_dict(cls, data):
        return cls(**data)
