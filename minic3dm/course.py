"""Exercise tooling for a class: student notebooks from the solution notebooks, and grading.

    python -m minic3dm.course exercises --out DIR [NOTEBOOK ...]
    python -m minic3dm.course check NOTEBOOK [--timeout S] [--json]
    python -m minic3dm.course site --out DIR [NOTEBOOK ...]    (the course as a website: minic3dm.site)

The notebooks follow the exercise contract of ``minic3dm.exercises`` (``notebooks/INSTRUCTORS.md``;
its names, e.g. ``BEGIN``, ``student_version``, ``execute``, are importable from here too).
``exercises`` writes each notebook's student version (solution regions replaced by a
``NotImplementedError`` stub, outputs cleared, everything else, hints included, identical).
``check`` executes a notebook and reads each check cell's outcome: passed (it printed
``<id>: passed``), failed (a ``CheckFailed`` or any other error, with its message) or not
attempted (``NotImplementedError``).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import nbformat

from minic3dm.exercises import (BEGIN, END, NOTEBOOKS_DIR, check_cell_id, execute, has_solutions, strip_solutions,
                                student_version)
from minic3dm.io import write_text

__all__ = [
    "ExerciseResult", "check_notebook", "default_notebooks", "format_report", "main", "notebook_problem", "results",
    "write_exercises",
    # the exercise contract, from minic3dm.exercises
    "BEGIN", "END", "NOTEBOOKS_DIR", "check_cell_id", "execute", "has_solutions", "strip_solutions", "student_version",
]


# ----------------------------------------------------------------------------- student notebooks


def write_exercises(out_dir: Path, notebooks: list[Path]) -> list[Path]:
    """Writes the student version of each notebook into ``out_dir`` (same file names).

    Raises:
        ValueError: ``out_dir`` is ``notebooks/`` (or inside it), a target would overwrite one of
            the source notebooks, or a notebook has no solution markers.
    """
    out_dir = Path(out_dir).resolve()
    sources = [Path(p).resolve() for p in notebooks]
    if out_dir == NOTEBOOKS_DIR or NOTEBOOKS_DIR in out_dir.parents:
        raise ValueError(f"--out must not be {NOTEBOOKS_DIR} or inside it (the solution notebooks live there, "
                         f"and the test command runs every notebook there); got {out_dir}")
    written = []
    for src in sources:
        target = out_dir / src.name
        if target in sources:
            raise ValueError(f"refusing to overwrite the source notebook {target}")
        nb = nbformat.read(src, as_version=4)
        if not has_solutions(nb):
            raise ValueError(f"{src} has no {BEGIN!r} markers")
        out_dir.mkdir(parents=True, exist_ok=True)
        write_text(target, nbformat.writes(student_version(nb)))
        written.append(target)
    return written


def default_notebooks() -> list[Path]:
    """``notebooks/*.ipynb`` that contain solution markers."""
    return [p for p in sorted(NOTEBOOKS_DIR.glob("*.ipynb")) if has_solutions(nbformat.read(p, as_version=4))]


# ----------------------------------------------------------------------------- grading


@dataclass
class ExerciseResult:
    """The outcome of one check cell: status is "passed", "failed" or "not attempted"."""

    id: str
    status: str
    message: str


def _error_line(output) -> str:
    return f"{output.get('ename', 'Error')}: {output.get('evalue', '')}".strip()


def results(nb) -> list[ExerciseResult]:
    """The per-exercise report of an EXECUTED notebook, read from its check cells' outputs."""
    report = []
    for cell in nb.cells:
        exercise_id = check_cell_id(cell)
        if exercise_id is None:
            continue
        errors = [o for o in cell.get("outputs", []) if o.get("output_type") == "error"]
        text = "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("output_type") == "stream")
        if errors and errors[0].get("ename") == "NotImplementedError":
            report.append(ExerciseResult(exercise_id, "not attempted", errors[0].get("evalue", "")))
        elif errors:
            error = errors[0]
            message = error.get("evalue", "") if error.get("ename") == "CheckFailed" else _error_line(error)
            report.append(ExerciseResult(exercise_id, "failed", message))
        elif f"{exercise_id}: passed" in text:
            report.append(ExerciseResult(exercise_id, "passed", text.strip().splitlines()[-1]))
        else:
            report.append(ExerciseResult(exercise_id, "failed", "the check cell did not report a result"))
    return report


def check_notebook(path: Path, timeout: int = 600, kernel_name: str = "python3") -> list[ExerciseResult]:
    """Executes a student's notebook (continuing past errors) and reports each exercise."""
    return results(execute(path, timeout, kernel_name))


def format_report(report: list[ExerciseResult]) -> str:
    lines = [f"{r.status:>13}  {r.id}" + (f"\n               {r.message}" if r.status == "failed" else "")
             for r in report]
    counts = {s: sum(r.status == s for r in report) for s in ("passed", "failed", "not attempted")}
    lines.append(f"{counts['passed']}/{len(report)} passed, {counts['failed']} failed, "
                 f"{counts['not attempted']} not attempted")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line


def notebook_problem(path: Path) -> str | None:
    """Why ``path`` is not a readable Jupyter notebook (None: it is one)."""
    if not Path(path).is_file():
        return f"no such notebook: {path}"
    try:
        nbformat.read(path, as_version=4)
    except (OSError, ValueError, KeyError, nbformat.ValidationError) as error:
        return f"{path}: not a Jupyter notebook ({str(error).splitlines()[0] if str(error) else type(error).__name__})"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m minic3dm.course", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    ex = commands.add_parser("exercises", help="write student notebooks (solutions replaced by stubs)")
    ex.add_argument("--out", required=True, type=Path, help="output folder (not notebooks/)")
    ex.add_argument("notebooks", nargs="*", type=Path,
                    help="solution notebooks (default: notebooks/*.ipynb with solution markers)")
    ch = commands.add_parser("check", help="execute a notebook and report each exercise")
    ch.add_argument("notebook", type=Path)
    ch.add_argument("--timeout", type=int, default=600, help="seconds per cell (default 600)")
    ch.add_argument("--kernel", default="python3", help="Jupyter kernel name (default python3)")
    ch.add_argument("--json", action="store_true", help="print the report as JSON")
    si = commands.add_parser("site", help="execute the notebooks and write the course as a static website")
    si.add_argument("--out", required=True, type=Path, help="the site's folder (new, empty, or a previous site)")
    si.add_argument("notebooks", nargs="*", type=Path, help="notebooks to include (default: notebooks/NN_*.ipynb)")
    si.add_argument("--timeout", type=int, default=900, help="seconds per cell (default 900)")
    args = parser.parse_args(argv)

    if args.command == "site":
        from minic3dm import site  # imports nbconvert; the other commands do not need it
        try:
            pages = site.build_site(args.out, args.notebooks or site.default_notebooks(), args.timeout)
        except ValueError as error:
            parser.error(str(error))
        except site.NotebookFailed as error:
            print(error, file=sys.stderr)
            return 1
        print(f"wrote {len(pages)} pages; open {pages[0]}")
        return 0

    if args.command == "exercises":
        for problem in filter(None, map(notebook_problem, args.notebooks)):
            parser.error(problem)
        if args.out.exists() and not args.out.is_dir():
            parser.error(f"argument --out: {args.out} exists and is not a folder")
        try:
            written = write_exercises(args.out, args.notebooks or default_notebooks())
        except ValueError as error:
            parser.error(str(error))
        print("\n".join(str(p) for p in written) or "no notebook with solution markers found")
        return 0 if written else 1

    problem = notebook_problem(args.notebook)
    if problem:
        parser.error(problem)
    if args.timeout <= 0:
        parser.error(f"argument --timeout: must be > 0 seconds, got {args.timeout}")
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        KernelSpecManager().get_kernel_spec(args.kernel)
    except NoSuchKernel:
        parser.error(f"argument --kernel: no Jupyter kernel named {args.kernel!r} (installed: "
                     f"{', '.join(sorted(KernelSpecManager().find_kernel_specs()))})")
    report = check_notebook(args.notebook, args.timeout, args.kernel)
    if not report:
        print(f"{args.notebook}: no check cells (checks.check(...)) found", file=sys.stderr)
        return 2
    print(json.dumps([asdict(r) for r in report], indent=1) if args.json else format_report(report))
    return 0 if all(r.status == "passed" for r in report) else 1


if __name__ == "__main__":
    sys.exit(main())
