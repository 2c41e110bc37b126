"""The course notebooks are committed clean, and the course map lists every one of them.

The notebooks themselves are executed by the test command (nbmake, see ``pyproject.toml``);
this file checks what execution cannot: that no outputs or execution counts are committed
(a learner opens a fresh notebook, and diffs stay readable) and that ``notebooks/README.md``
maps the whole course.
"""
from pathlib import Path

import nbformat
import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
COURSE = sorted(NOTEBOOKS.glob("[0-9][0-9]_*.ipynb"))


def test_the_course_has_notebooks():
    assert len(COURSE) >= 1, f"no course notebooks found in {NOTEBOOKS}"


@pytest.mark.parametrize("path", COURSE, ids=[p.name for p in COURSE])
def test_notebook_is_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for n, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        assert cell.outputs == [], f"{path.name}: cell {n} has outputs; clear them before committing"
        assert cell.execution_count is None, f"{path.name}: cell {n} has an execution count; clear it"


@pytest.mark.parametrize("path", COURSE, ids=[p.name for p in COURSE])
def test_course_map_lists_the_notebook(path):
    readme = (NOTEBOOKS / "README.md").read_text()
    assert path.name in readme, f"notebooks/README.md does not list {path.name}"
