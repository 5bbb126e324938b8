"""Numbers a reader can trust: every decimal number in a lesson's prose is printed by a cell of that lesson.

The rule (DESIGN.md, Evidence): a decimal number in a markdown cell of ``notebooks/*.ipynb`` must appear in
the stored outputs of a code cell of the same notebook (a figure of the paper printed from
``kipode.paper``, a figure of another lesson or a training run loaded from the committed JSON that holds
it and printed). The prose may round: ``0.4`` is printed by a cell that prints ``0.41`` (up to two more
decimals). Exempt: section, equation, table, figure, notebook and lesson-part numbers (``Sec. 3.2``,
``Eq. 6``), version strings (``0.1.0``), and code in backticks or fenced blocks (``sigma=0.25``: the code a
reader types, not a result).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))

# a decimal number not inside a dotted token (0.1.0, 3.2.1) nor glued to a word (x1.5)
NUMBER = re.compile(r"(?<![\w.])(\d+\.\d+)(?![\w.]*\d)")
# what may stand just before an exempt number: a reference to a part of the paper or of a lesson
REFERENCE = re.compile(r"(?:\b(?:Secs?|Sections?|Eqs?|Equations?|Tables?|Figs?|Figures?|Appendix|notebooks?|"
                       r"versions?)\.?|§)\s*\(?$", re.I)
MAX_EXTRA_DECIMALS = 2


def prose(markdown: str) -> str:
    """A markdown cell's text without code (fenced blocks, backticks) and link targets."""
    text = re.sub(r"```.*?```", " ", markdown, flags=re.S)
    text = re.sub(r"`[^`\n]*`", " ", text)
    return re.sub(r"\]\([^)]*\)", "]", text)


def prose_numbers(markdown: str) -> list[tuple[str, str]]:
    """The non-exempt decimal numbers of a markdown cell, each with a little of its context."""
    text = prose(markdown)
    found = []
    for m in NUMBER.finditer(text):
        if REFERENCE.search(text[max(0, m.start() - 16):m.start()]):
            continue
        found.append((m.group(1), " ".join(text[max(0, m.start() - 50):m.end() + 20].split())))
    return found


def output_text(notebook: dict) -> str:
    """All text a notebook's code cells printed or displayed (streams, text/plain, HTML, markdown)."""
    parts = []
    for cell in notebook["cells"]:
        for out in cell.get("outputs", []) if cell["cell_type"] == "code" else []:
            if "text" in out:
                parts.append("".join(out["text"]))
            for key in ("text/plain", "text/html", "text/markdown", "text/latex"):
                if key in out.get("data", {}):
                    parts.append("".join(out["data"][key]))
    return "\n".join(parts)


def is_printed(number: str, printed: set[str]) -> bool:
    """``number`` as printed, or a printed number with up to two more decimals that rounds to it."""
    if number in printed:
        return True
    k, value = len(number.split(".")[1]), float(number)
    for p in printed:
        extra = len(p.split(".")[1]) - k
        if 0 < extra <= MAX_EXTRA_DECIMALS and abs(round(float(p), k) - value) < 1e-9:
            return True
    return False


def unprinted_numbers(path: Path) -> list[str]:
    notebook = json.loads(path.read_text(encoding="utf-8"))
    printed = {m.group(1) for m in NUMBER.finditer(output_text(notebook))}
    missing = []
    for i, cell in enumerate(notebook["cells"]):
        if cell["cell_type"] != "markdown":
            continue
        for number, context in prose_numbers("".join(cell["source"])):
            if not is_printed(number, printed):
                missing.append(f"cell {i}: {number} in '... {context} ...'")
    return missing


def test_the_rule_reads_prose_as_intended():
    md = ("The meanLL is 3.06 (Sec. 3.2, Eq. 6, Table 2, notebook 07), kipode 0.1.0; `tau=8.5` and\n"
          "```python\nx = 1.25\n```\nabout 0.4 nats [link](http://a.b/1.5)")
    assert [n for n, _ in prose_numbers(md)] == ["3.06", "0.4"]
    assert is_printed("0.4", {"0.41"}) and is_printed("3.06", {"3.06"})
    assert not is_printed("0.4", {"0.5"}) and not is_printed("3.06", {"3.1"})
    assert not is_printed("0.4", {"0.4123"})


# Lessons whose prose is known to quote numbers no cell prints, each with the issue that fixes it (the xfail
# is strict: a lesson that passes must leave this table). None at present.
NOT_YET: dict[str, str] = {}


@pytest.mark.parametrize("notebook", [
    pytest.param(p, marks=pytest.mark.xfail(reason=NOT_YET[p.stem], strict=True)) if p.stem in NOT_YET
    else p for p in NOTEBOOKS], ids=lambda p: p.stem)
def test_every_prose_number_is_printed_by_a_cell(notebook):
    missing = unprinted_numbers(notebook)
    assert not missing, (f"{notebook.name}: {len(missing)} decimal numbers in the prose that no cell of "
                         "the notebook prints (print them from the cell that computes them, from "
                         "kipode.paper, or from the committed JSON that holds them):\n  "
                         + "\n  ".join(missing))
