"""The exercise tooling on a three-exercise fixture notebook: student versions, execution, grading;
and, read without executing them (the test command runs them), the real course notebooks.

Kernel start-up dominates, so only two kernels run: the student notebook executed strictly,
and one notebook that chains the solution, student, one-wrong and one-library-call versions,
graded through the command line and split into its four parts.
"""
import json
import re
from pathlib import Path

import nbformat
import pytest
from nbclient.exceptions import CellExecutionError

from minic3dm import checks, course, exercises

FIXTURE = Path(__file__).parent / "fixtures" / "exercises_solution.ipynb"
IDS = ["pseudo_huber", "chamfer", "deform"]
ONE_SIDED = "    return torch.cdist(a, b).min(0).values.mean()"
LIBRARY_DEFORM = ["    from minic3dm.nets import deform as library_deform", "    return library_deform(basis, alpha)"]


def solution_lines(nb) -> list[str]:
    """The lines strictly between BEGIN and END SOLUTION, over all cells."""
    lines, inside = [], False
    for cell in nb.cells:
        for line in cell.source.splitlines():
            if line.strip() in (course.BEGIN, course.END):
                inside = line.strip() == course.BEGIN
            elif inside:
                lines.append(line.strip())
    return lines


@pytest.fixture(scope="module")
def student(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("student")
    assert course.main(["exercises", "--out", str(out), str(FIXTURE)]) == 0
    return out / FIXTURE.name


def test_student_notebook_has_no_solution_code(student):
    source, stub = nbformat.read(FIXTURE, as_version=4), nbformat.read(student, as_version=4)
    lines = solution_lines(source)
    assert len(lines) == 5
    text = "\n".join(c.source for c in stub.cells)
    for line in lines:
        assert line not in text
    assert course.BEGIN not in text and course.END not in text
    assert text.count("raise NotImplementedError(\"Exercise ") == 3
    assert '    raise NotImplementedError("Exercise chamfer: write your solution here")' in text


def test_student_notebook_keeps_everything_else(student):
    source, stub = nbformat.read(FIXTURE, as_version=4), nbformat.read(student, as_version=4)
    assert len(source.cells) == len(stub.cells)
    for a, b in zip(source.cells, stub.cells):
        assert a.metadata == b.metadata and a.cell_type == b.cell_type
        kept = [l for l in a.source.splitlines() if l.strip() not in solution_lines(source)
                and l.strip() not in (course.BEGIN, course.END)]
        assert [l for l in b.source.splitlines() if "NotImplementedError" not in l] == kept
        if b.cell_type == "code":
            assert b.outputs == [] and b.execution_count is None
    assert sum("# HINT:" in c.source for c in stub.cells) == 3


def test_refuses_to_overwrite_sources_or_write_into_notebooks(tmp_path):
    with pytest.raises(ValueError, match="overwrite the source"):
        course.write_exercises(FIXTURE.parent, [FIXTURE])
    with pytest.raises(ValueError, match="must not be"):
        course.write_exercises(course.NOTEBOOKS_DIR / "student", [FIXTURE])
    with pytest.raises(ValueError, match="without"):
        course.strip_solutions("    ### BEGIN SOLUTION\n    x = 1", "x")


def test_check_rejects_a_bad_timeout(capsys):
    with pytest.raises(SystemExit):
        course.main(["check", str(FIXTURE), "--timeout", "0"])
    assert "argument --timeout: must be > 0" in capsys.readouterr().err


@pytest.mark.slow
def test_student_notebook_stops_at_the_first_exercise(student):
    with pytest.raises(CellExecutionError) as error:
        course.execute(student, timeout=120, allow_errors=False)
    assert error.value.ename == "NotImplementedError"
    assert "Exercise pseudo_huber" in error.value.evalue


@pytest.mark.slow
def test_check_reports_solved_unsolved_one_wrong_and_one_library_call(student, tmp_path, capsys):
    def replace_solution(nb, function, lines):
        cell = next(c for c in nb.cells if c.source.startswith(f"def {function}"))
        body = cell.source.splitlines()
        begin = body.index("    " + course.BEGIN)
        cell.source = "\n".join(body[: begin + 1] + lines + body[body.index("    " + course.END):])
        return nb

    solved = nbformat.read(FIXTURE, as_version=4)
    unsolved = nbformat.read(student, as_version=4)
    wrong = replace_solution(nbformat.read(FIXTURE, as_version=4), "chamfer", [ONE_SIDED])
    library = replace_solution(nbformat.read(FIXTURE, as_version=4), "deform", LIBRARY_DEFORM)
    cells = solved.cells + unsolved.cells + wrong.cells + library.cells
    for i, cell in enumerate(cells):
        cell.id = f"cell-{i}"
    chained = nbformat.v4.new_notebook(cells=cells, metadata=solved.metadata)
    path = tmp_path / "chained.ipynb"
    nbformat.write(chained, path)

    assert course.main(["check", str(path), "--json", "--timeout", "120"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in report] == IDS * 4
    solved_part, unsolved_part, wrong_part, library_part = report[:3], report[3:6], report[6:9], report[9:]
    assert [r["status"] for r in solved_part] == ["passed"] * 3
    assert [r["status"] for r in unsolved_part] == ["not attempted"] * 3
    assert [r["status"] for r in wrong_part] == ["passed", "failed", "passed"]
    assert "one-sided" in wrong_part[1]["message"]
    assert [r["status"] for r in library_part] == ["passed", "passed", "failed"]
    assert "your solution calls minic3dm.nets.deform" in library_part[2]["message"]


def test_exit_status_and_text_report(monkeypatch, capsys):
    passed = [course.ExerciseResult(i, "passed", f"{i}: passed") for i in IDS]
    monkeypatch.setattr(course, "check_notebook", lambda *args: passed)
    assert course.main(["check", str(FIXTURE)]) == 0
    assert "3/3 passed" in capsys.readouterr().out
    mixed = passed[:2] + [course.ExerciseResult("rotation_distance", "failed", "rotation_distance: on ...")]
    monkeypatch.setattr(course, "check_notebook", lambda *args: mixed)
    assert course.main(["check", str(FIXTURE)]) == 1
    out = capsys.readouterr().out
    assert "failed  rotation_distance" in out and "rotation_distance: on ..." in out


def test_exercise_ids_from_metadata_or_call():
    cell = nbformat.v4.new_code_cell('checks.check("chamfer", my_chamfer)')
    assert course.check_cell_id(cell) == "chamfer"
    cell.metadata = {"nbgrader": {"grade_id": "d_depth-check"}}
    assert course.check_cell_id(cell) == "d_depth"


# ----------------------------------------------------------------------------- the real course notebooks

HEADER = re.compile(r"\*\*Exercise (\w+) \((core|stretch), ~(\d+) min\)\*\*")
GUIDE_ROW = re.compile(r"^\| `(\w+)` \| (\d\d) \| (core|stretch) \| (\d+) min \|", re.M)


def solution_cells(nb):
    """(index, exercise id) of every cell with a solution region."""
    return [(i, exercises._grade_id(c, "-solution")) for i, c in enumerate(nb.cells)
            if c.cell_type == "code" and any(l.strip() == course.BEGIN for l in c.source.splitlines())]


def test_course_notebooks_follow_the_exercise_contract():
    seen = []
    for path in course.default_notebooks():
        nb = nbformat.read(path, as_version=4)
        headers = {m[0] for c in nb.cells if c.cell_type == "markdown" for m in HEADER.findall(c.source)}
        for i, exercise in solution_cells(nb):
            assert nb.cells[i].metadata["nbgrader"] == {"grade": False, "solution": True, "locked": False,
                                                        "grade_id": f"{exercise}-solution", "schema_version": 3}
            check = nb.cells[i + 1]
            assert re.fullmatch(rf'checks\.check\("{exercise}", \w+\)', check.source.strip()), (path.name, check.source)
            assert check.metadata["nbgrader"] == {"grade": True, "solution": False, "locked": True, "points": 1,
                                                  "grade_id": f"{exercise}-check", "schema_version": 3}
            assert exercise in headers, f"{path.name}: no **Exercise {exercise} (...)** header"
            seen.append(exercise)
    assert sorted(seen) == sorted(checks.EXERCISES)  # each exercise exactly once


def test_course_student_notebooks_have_no_solution_code(tmp_path):
    sources = course.default_notebooks()
    written = course.write_exercises(tmp_path, sources)
    assert [p.name for p in written] == [p.name for p in sources]
    for src, out in zip(sources, written):
        nb, stub = nbformat.read(src, as_version=4), nbformat.read(out, as_version=4)
        stubs = dict(solution_cells(nb))
        assert len(nb.cells) == len(stub.cells)
        for i, (a, b) in enumerate(zip(nb.cells, stub.cells)):
            kept, inside = [], False
            for line in a.source.splitlines():
                if line.strip() in (course.BEGIN, course.END):
                    inside = line.strip() == course.BEGIN
                elif not inside:
                    kept.append(line)
            lines = b.source.splitlines()
            raised = [l for l in lines if l.strip().startswith("raise NotImplementedError(")]
            assert len(raised) == (1 if i in stubs else 0), f"{src.name}: cell {i}"
            if i in stubs:
                assert f'Exercise {stubs[i]}: ' in raised[0]
            assert [l for l in lines if l not in raised] == kept, f"{src.name}: cell {i} differs beyond its solution"


def test_instructor_guide_lists_each_exercise_as_its_notebook_does():
    guide = {row[0]: (row[1], row[2], int(row[3]))
             for row in GUIDE_ROW.findall((course.NOTEBOOKS_DIR / "INSTRUCTORS.md").read_text())}
    notebooks = {}
    for path in course.default_notebooks():
        nb = nbformat.read(path, as_version=4)
        for c in nb.cells:
            if c.cell_type == "markdown":
                for exercise, level, minutes in HEADER.findall(c.source):
                    notebooks[exercise] = (path.name[:2], level, int(minutes))
    assert guide == notebooks
