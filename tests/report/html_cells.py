"""Read the numbers a report page shows: every element carrying ``data-*`` attributes, with its text."""

from __future__ import annotations

from html.parser import HTMLParser


class _Cells(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.cells: list[tuple[dict[str, str], str]] = []
        self._stack: list[tuple[str, dict[str, str], list[str]]] = []
        self.text: list[str] = []
        self.tags: list[tuple[str, dict[str, str]]] = []

    def handle_starttag(self, tag, attrs):
        a = {k: (v or "") for k, v in attrs}
        self.tags.append((tag, a))
        data = {k[5:]: v for k, v in a.items() if k.startswith("data-")}
        if data:
            self._stack.append((tag, data, []))

    def handle_endtag(self, tag):
        if self._stack and self._stack[-1][0] == tag:
            _, data, text = self._stack.pop()
            self.cells.append((data, "".join(text).strip()))

    def handle_data(self, data):
        self.text.append(data)
        for _, _, text in self._stack:
            text.append(data)


def parse(html: str) -> _Cells:
    p = _Cells()
    p.feed(html)
    p.close()
    return p


def number(text: str) -> float:
    """'1,234' -> 1234.0; '−4' (minus sign) -> -4.0; '+3' -> 3.0."""
    return float(text.replace(",", "").replace("−", "-").replace("+", "").strip())


def cell_values(html: str, **match: str) -> dict[tuple, float]:
    """{(attribute values not in ``match``...): number} for cells whose attributes include ``match``."""
    out = {}
    for data, text in parse(html).cells:
        if all(data.get(k.replace("_", "-")) == v for k, v in match.items()):
            key = tuple(sorted((k, v) for k, v in data.items() if k.replace("-", "_") not in match))
            out[key] = number(text)
    return out


def visible_text(html: str) -> str:
    return " ".join(" ".join(parse(html).text).split())
