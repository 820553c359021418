"""Every number in a table of README.md and docs/*.md comes from a results file that a committed benchmark writes
(issue 16: checks that can fail).

The rule, kept simple on purpose:

* A table belongs to the section it sits in: the text from the heading above it to the next heading. The section
  names its results with ``results: `docs/results/NAME.json``` (several: ``results: `docs/results/a.json`,
  `docs/results/b.json```); the benchmarks write that phrase (``rest_common.results_note``).
* Every number in a table's body cells (not the header row; text in `code` and link targets are skipped, and a
  number glued to letters, as in ``s1``, ``p99`` or ``10th``, is a name, not a number) must be a value somewhere in
  those files, as the cell rounds it: ``0.027`` matches 0.0271 and 0.027, ``28.8`` matches 28.79, ``5,209``
  matches 5209, ``3.3e-04`` matches 0.00033. A cell with ``%`` also matches a fraction (``10%`` is 0.1). Units
  and signs around the number (ms, s, MB, ×, +0) do not matter. Nothing else is computed: a benchmark stores
  each number its table shows.
* A table with numbers whose section names no results file fails, naming the file and the section, unless it is
  listed in NOT_MEASURED with the reason (settings, not measurements).
* Every ``docs/results/NAME.json`` the docs mention exists, and each is listed in benchmarks/README.md with the
  command that writes it.
"""

from __future__ import annotations

import bisect
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# (document, section heading): why its table's numbers need no results file
NOT_MEASURED = {
    ("docs/reliability.md", "Limits"): "the server settings' defaults and the HTTP statuses they answer with",
    ("docs/engines.md", "An Audio2Face-3D client: change the address"): "what each A2F-3D parameter does ([0, 1])",
}

RESULTS_REF = re.compile(r"results:\s+((?:`docs/results/[\w.-]+\.json`(?:,\s+)?)+)")  # may wrap lines
RESULTS_PATH = re.compile(r"docs/results/[\w.-]+\.json")
NUMBER = re.compile(r"(?<![\w.,])([+\-−]?)(\d{1,3}(?:,\d{3})+|\d+)(\.\d+)?(?:[eE]([+\-−]?\d+))?(?![\w])")


@dataclass
class Table:
    doc: str
    section: str
    line: int
    rows: list[list[str]]  # body rows' cells; the header row and the |---| row left out
    results: list[str]  # the results files the section names

    def __str__(self) -> str:
        return f"{self.doc}:{self.line} (section '{self.section}')"


def numbers(cell: str) -> list[tuple[str, float, float]]:
    """(text, value, half a unit of its last shown digit) of every number in a cell."""
    cell = re.sub(r"`[^`]*`", " ", cell)
    cell = re.sub(r"\]\([^)]*\)", "]", cell)
    out = []
    for m in NUMBER.finditer(cell):
        sign, whole, frac, exp = m.groups()
        value = float(whole.replace(",", "") + (frac or "")) * (-1 if sign in ("-", "−") else 1)
        power = int(exp.replace("−", "-")) if exp else 0
        value *= 10.0**power
        tolerance = 0.5 * 10.0 ** (power - (len(frac) - 1 if frac else 0))
        out.append((m.group(0), value, tolerance))
    return out


def json_values(data: object) -> list[float]:
    if isinstance(data, bool):
        return []
    if isinstance(data, (int, float)):
        return [float(data)] if math.isfinite(data) else []  # NaN would unsort the list the search bisects
    if isinstance(data, dict):
        return [v for x in data.values() for v in json_values(x)]
    if isinstance(data, list):
        return [v for x in data for v in json_values(x)]
    return []


def found(value: float, tolerance: float, values: list[float]) -> bool:
    """A value of the sorted list within the tolerance (and a hair of float error) of ``value``."""
    slack = tolerance * (1 + 1e-9) + 1e-12
    i = bisect.bisect_left(values, value - slack)
    return i < len(values) and values[i] <= value + slack


def unmatched(cell: str, values: list[float]) -> list[str]:
    percent = "%" in cell
    return [text for text, v, tol in numbers(cell)
            if not found(v, tol, values) and not (percent and found(v / 100, tol / 100, values))]  # fmt: skip


def tables(doc: str, text: str) -> list[Table]:
    """The tables of a Markdown document, each with the results files its section names."""
    lines = text.splitlines()
    out: list[Table] = []
    section, section_text, pending, fence = "(top)", [], [], False
    current: list[tuple[int, str]] = []

    def close_section() -> None:
        named = [p for m in RESULTS_REF.finditer("\n".join(section_text)) for p in RESULTS_PATH.findall(m.group(1))]
        for t in pending:
            t.results = named
        out.extend(pending)
        pending.clear()

    def close_table() -> None:
        if current:
            body = [r for _, r in current[1:] if not re.fullmatch(r"\|[\s:|-]+\|?", r.strip())]
            rows = [[c.strip() for c in r.strip().strip("|").split("|")] for r in body]
            pending.append(Table(doc, section, current[0][0], rows, []))
            current.clear()

    for n, line in enumerate(lines, 1):
        if line.startswith("```"):
            fence = not fence
        if not fence and line.startswith("|"):
            current.append((n, line))
            continue
        close_table()
        if not fence and re.match(r"#{1,6} ", line):
            close_section()
            section, section_text = line.lstrip("#").strip(), []
        else:
            section_text.append(line)
    close_table()
    close_section()
    return out


ALL = [t for path in DOCS for t in tables(path.relative_to(ROOT).as_posix(), path.read_text())]


def _values(path: str, cache: dict[str, list[float]] = {}) -> list[float]:  # noqa: B006 - a cache on purpose
    if path not in cache:
        cache[path] = sorted(json_values(json.loads((ROOT / path).read_text())))
    return cache[path]


@pytest.mark.parametrize("table", ALL, ids=[str(t) for t in ALL])
def test_table_numbers_come_from_its_results(table: Table) -> None:
    cells = [c for row in table.rows for c in row if numbers(c)]
    if not cells:
        return
    if not table.results:
        reason = NOT_MEASURED.get((table.doc, table.section))
        assert reason, (
            f"{table}: a table with numbers ({numbers(cells[0])[0][0]}, …) whose section "
            "names no results file; a benchmark that writes `docs/results/NAME.json` should write the table and "
            "'results: `docs/results/NAME.json`' beside it"
        )
        return
    missing = [p for p in table.results if not (ROOT / p).is_file()]
    assert not missing, f"{table}: results file(s) not written yet: {', '.join(missing)} (rerun the benchmark)"
    values = sorted(v for p in table.results for v in _values(p))
    wrong = [f"{'|'.join(row)}: {', '.join(bad)}" for row in table.rows if (bad := [x for c in row
             for x in unmatched(c, values)])]  # fmt: skip
    assert not wrong, f"{table}: numbers not in {', '.join(table.results)}:\n" + "\n".join(wrong)


def test_every_results_file_the_docs_name_exists() -> None:
    named = {(str(path.relative_to(ROOT)), p) for path in DOCS for p in RESULTS_PATH.findall(path.read_text())}
    missing = sorted(f"{doc}: {p}" for doc, p in named if not (ROOT / p).is_file())
    assert not missing, "results files named in the docs but not written (rerun their benchmarks):\n" + "\n".join(
        missing
    )


def test_every_results_file_has_its_command() -> None:
    """benchmarks/README.md lists the command behind every results file, so each has a committed source."""
    listed = (ROOT / "benchmarks" / "README.md").read_text()
    files = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs" / "results").glob("*.json"))
    assert [f for f in files if f not in listed] == []


def test_the_rule_itself() -> None:
    values = sorted([0.0271, 28.79, 5209.0, 0.00033, 0.1, -1.0, 0.0, 1.0])
    assert unmatched("| 0.027 |", values) == [] and unmatched("28.8 ms", values) == []
    assert unmatched("5,209 (all 1)", values) == [] and unmatched("3.3e-04", values) == []
    assert unmatched("10% ⚠", values) == [] and unmatched("-1", values) == [] and unmatched("+0", values) == []
    assert unmatched("0.028", values) == ["0.028"] and unmatched("10", values) == ["10"]
    assert unmatched("s1, v1/raw, 10th, `--max 7`, p99", values) == []
    t = tables(
        "x.md", "## A\n\nresults: `docs/results/x.json`, `docs/results/y.json`.\n\n| a | b |\n|---|---:|\n| x | 1 |\n"
    )
    assert t[0].results == ["docs/results/x.json", "docs/results/y.json"] and t[0].rows == [["x", "1"]]
