"""The exercise contract of the course notebooks (``notebooks/INSTRUCTORS.md``), and running one.

A solution cell (nbgrader metadata ``grade_id = "<id>-solution"``) holds the part a student
writes between the lines ``### BEGIN SOLUTION`` and ``### END SOLUTION``; the next cell is the
check cell ``checks.check("<id>", <function>)`` (``grade_id = "<id>-check"``). The student
version of a notebook replaces each solution region by ``raise NotImplementedError("Exercise
<id>: ...")`` at the same indentation and clears the outputs.

What the class tooling (``minic3dm.course``: student notebooks, grading) and the course website
(``minic3dm.site``) both read; it imports neither.
"""
from __future__ import annotations

import copy
import re
from pathlib import Path

import nbformat

NOTEBOOKS_DIR = Path(__file__).resolve().parent.parent / "notebooks"
BEGIN, END = "### BEGIN SOLUTION", "### END SOLUTION"
_CHECK_CALL = re.compile(r"""checks\.check\(\s*["']([A-Za-z0-9_]+)["']""")


def _grade_id(cell, suffix: str) -> str | None:
    grade_id = cell.get("metadata", {}).get("nbgrader", {}).get("grade_id", "")
    return grade_id[: -len(suffix)] if grade_id.endswith(suffix) else None


def check_cell_id(cell) -> str | None:
    """The exercise id of a check cell (nbgrader ``<id>-check``, else the ``checks.check`` call)."""
    if cell.cell_type != "code":
        return None
    found = _CHECK_CALL.search(cell.source)
    return _grade_id(cell, "-check") or (found.group(1) if found else None)


def has_solutions(nb) -> bool:
    """True when a code cell of ``nb`` has a ``### BEGIN SOLUTION`` line."""
    return any(c.cell_type == "code" and any(l.strip() == BEGIN for l in c.source.splitlines()) for c in nb.cells)


def strip_solutions(source: str, exercise_id: str) -> str:
    """Replaces every BEGIN/END SOLUTION region of a cell's source by a NotImplementedError stub.

    Raises:
        ValueError: a region without its END (or an END without a BEGIN).
    """
    out, indent = [], None
    for line in source.splitlines():
        marker = line.strip()
        if marker == BEGIN:
            if indent is not None:
                raise ValueError(f"exercise {exercise_id}: {BEGIN!r} inside a solution region")
            indent = line[: len(line) - len(line.lstrip())]
            out.append(f'{indent}raise NotImplementedError("Exercise {exercise_id}: write your solution here")')
        elif marker == END:
            if indent is None:
                raise ValueError(f"exercise {exercise_id}: {END!r} without {BEGIN!r}")
            indent = None
        elif indent is None:
            out.append(line)
    if indent is not None:
        raise ValueError(f"exercise {exercise_id}: {BEGIN!r} without {END!r}")
    return "\n".join(out)


def student_version(nb):
    """A copy of ``nb`` with solution regions stubbed and every output cleared."""
    nb = copy.deepcopy(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        cell.outputs, cell.execution_count = [], None
        if any(l.strip() in (BEGIN, END) for l in cell.source.splitlines()):
            following = next((check_cell_id(c) for c in nb.cells[i + 1:] if check_cell_id(c)), None)
            exercise_id = _grade_id(cell, "-solution") or following or f"cell {i}"
            cell.source = strip_solutions(cell.source, exercise_id)
    return nb



def execute(path: Path, timeout: int = 600, kernel_name: str = "python3", allow_errors: bool = True):
    """Runs the notebook at ``path`` in a fresh kernel (working directory: its folder)."""
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=timeout, kernel_name=kernel_name, allow_errors=allow_errors,
                            resources={"metadata": {"path": str(Path(path).resolve().parent)}})
    client.execute()
    return nb
