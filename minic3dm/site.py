"""The course as a static website: every notebook executed and rendered with its outputs, offline.

    python -m minic3dm.course site --out site/ [NOTEBOOK ...]

What lands in ``--out``:

    index.html          notebooks/README.md: the course map (each notebook linked), times, glossary
    instructors.html    notebooks/INSTRUCTORS.md, each exercise id linked to its place in a notebook
    NN_name.html        one page per notebook, executed: figures, tables, printed numbers, 3D views;
    NN_name_files/      its figures, as PNG files
    _static/            stylesheets (JupyterLab's, from nbconvert) and MathJax 2 (from the
                        jupyter-server-mathjax package): pages load nothing from the network

Notebooks run as the test command runs them (nbmake): a fresh kernel, working directory the
notebook's folder; a failing cell stops the build. The kernels get one torch thread
(``OMP_NUM_THREADS=1``) unless the environment sets ``OMP_NUM_THREADS``. Exercises stand out:
the markdown cell with the ``**Exercise <id> (level, ~N min)**`` header is boxed and anchored
at ``#exercise-<id>``, the solution cell shows the student's version (``exercises.student_version``)
with the solution folded under it, and the check cell is labelled as the check. The site is built in a sibling folder
and moved into place at the end, so a failed build leaves the previous site untouched.
"""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import jinja2
import nbformat
from markupsafe import Markup
from nbclient.exceptions import CellExecutionError

from minic3dm import exercises

MARKER = ".minic3dm-site"
EXERCISE_HEADER = re.compile(r"\*\*Exercise (\w+) \((core|stretch), ~(\d+) min\)\*\*")
_CODE_FILE = re.compile(r"`(?:notebooks/)?([\w.-]+\.(?:ipynb|md))`")
_CODE_SPAN = re.compile(r"`(\w+)`")
_STATIC = Path(__file__).resolve().parent / "site_static"

# Cells only (no <head>): the page around them is PAGE below. Extends nbconvert's lab template.
CELLS_TEMPLATE = r"""{%- extends 'base.html.j2' -%}
{% block markdowncell %}
{%- set role = cell.metadata.get('site', {}) -%}
{%- if role.get('exercises') -%}
<section class="site-exercise">
{%- for id in role.exercises %}<span class="site-anchor" id="exercise-{{ id }}"></span>{% endfor -%}
{{ super() }}
</section>
{%- else -%}{{ super() }}{%- endif -%}
{% endblock markdowncell %}
{% block codecell %}
{%- set role = cell.metadata.get('site', {}) -%}
{%- if role.get('solution') -%}
<section class="site-solution">
<p class="site-label">Exercise <code>{{ role.solution }}</code>: the cell you write (the student version)</p>
<div class="site-stub">{{ role.stub | highlight_code(metadata=cell.metadata) | clean_html }}</div>
<details><summary>Show the solution</summary>
{{ super() }}
</details>
</section>
{%- elif role.get('check') -%}
<section class="site-check">
<p class="site-label">Check of exercise <code>{{ role.check }}</code></p>
{{ super() }}
</section>
{%- else -%}{{ super() }}{%- endif -%}
{% endblock codecell %}
"""

PAGE = jinja2.Environment(autoescape=True).from_string(r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1.0">
<link rel="icon" href="data:,">{# no icon: a server would answer the browser's /favicon.ico with 404 #}
<title>{{ title }}{% if current != 'index' %} · minic3dm: the course{% endif %}</title>
{%- for css in stylesheets %}
<link rel="stylesheet" href="_static/{{ css }}">
{%- endfor %}
<script src="_static/mathjax-config.js"></script>
<script src="_static/mathjax/MathJax.js?config=TeX-AMS-MML_HTMLorMML-full"></script>
</head>
<body data-jp-theme-light="true" data-jp-theme-name="JupyterLab Light">
<nav class="site-nav">
<a class="site-home{% if current == 'index' %} site-current{% endif %}" href="index.html">minic3dm: the course</a>
<ol>
{%- for page in pages %}
<li><a href="{{ page.stem }}.html"{% if page.stem == current %} class="site-current"{% endif %}>{{ page.short_title }}</a></li>
{%- endfor %}
</ol>
<a href="instructors.html"{% if current == 'instructors' %} class="site-current"{% endif %}>Instructor guide</a>
</nav>
<main class="site-main">
{{ content }}
{%- if prev or next %}
<nav class="site-pager">
{%- if prev %}<a class="site-prev" href="{{ prev.stem }}.html">&larr; {{ prev.short_title }}</a>{% endif %}
{%- if next %}<a class="site-next" href="{{ next.stem }}.html">{{ next.short_title }} &rarr;</a>{% endif %}
</nav>
{%- endif %}
<footer class="site-footer">Built by <code>python -m minic3dm.course site</code> on {{ built }}.</footer>
</main>
</body>
</html>
""")


class NotebookFailed(RuntimeError):
    """A notebook's cell raised while the site was being built; the message names the notebook."""


@dataclass
class Page:
    """One notebook's page: ``stem.html``; ``title`` is the notebook's first heading."""

    stem: str
    title: str

    @property
    def short_title(self) -> str:
        """The title up to its first colon ("05 · Cameras and reprojection")."""
        return self.title.split(":")[0]


def notebook_title(nb, fallback: str) -> str:
    """The text of the first ``# `` heading of ``nb``'s first markdown cell, else ``fallback``."""
    for cell in nb.cells:
        if cell.cell_type == "markdown":
            for line in cell.source.splitlines():
                if line.startswith("# "):
                    return line[2:].strip()
            break
    return fallback


def link_course_files(markdown: str, targets: dict[str, str]) -> str:
    """Turns each code span naming a key of ``targets`` (```03_c3dpo.ipynb```, ```INSTRUCTORS.md```,
    an exercise id) into a link to its value, outside fenced code blocks."""

    def link(match):
        name = match.group(1)
        return f"[{match.group(0)}]({targets[name]})" if name in targets else match.group(0)

    out, fenced = [], False
    for line in markdown.split("\n"):
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif not fenced:
            line = _CODE_SPAN.sub(link, _CODE_FILE.sub(link, line))
        out.append(line)
    return "\n".join(out)


def mark_exercises(nb) -> dict[str, str]:
    """Marks the exercise cells of ``nb`` for the template (in place), in ``cell.metadata["site"]``.

    A markdown cell whose exercise header follows other text (a section's opening) is split at
    the header's line, so that the box holds the exercise's statement only.

    Returns:
        the exercise ids of ``nb`` found in markdown headers, each mapped to its anchor.
    """
    stubs = exercises.student_version(nb).cells
    cells, anchors = [], {}
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "markdown":
            ids = [m.group(1) for m in EXERCISE_HEADER.finditer(cell.source)]
            if ids:
                start = cell.source.rfind("\n", 0, EXERCISE_HEADER.search(cell.source).start()) + 1
                if cell.source[:start].strip():
                    cells.append(nbformat.v4.new_markdown_cell(cell.source[:start]))
                    cell.source = cell.source[start:]
                cell.metadata["site"] = {"exercises": ids}
                anchors.update({id_: f"exercise-{id_}" for id_ in ids})
        elif exercises.check_cell_id(cell):
            cell.metadata["site"] = {"check": exercises.check_cell_id(cell)}
        elif stubs[i].source != cell.source:
            following = next((exercises.check_cell_id(c) for c in nb.cells[i + 1:] if exercises.check_cell_id(c)), None)
            grade_id = cell.metadata.get("nbgrader", {}).get("grade_id", "")
            exercise_id = grade_id.removesuffix("-solution") if grade_id.endswith("-solution") else following
            cell.metadata["site"] = {"solution": exercise_id or f"cell {i}", "stub": stubs[i].source}
        cells.append(cell)
    nb.cells = cells
    return anchors


def _exporter():
    from nbconvert import HTMLExporter
    from traitlets.config import Config

    return HTMLExporter(template_name="lab", extra_loaders=[jinja2.DictLoader({"site-cells.j2": CELLS_TEMPLATE})],
                        template_file="site-cells.j2",
                        config=Config({"ExtractOutputPreprocessor": {"enabled": True}}))


def render_notebook(nb, stem: str, targets: dict[str, str]) -> tuple[str, dict[str, bytes], dict[str, str]]:
    """An executed notebook's cells as HTML, its figures ``{path: bytes}``, its exercise anchors."""
    nb = nbformat.from_dict(nb)
    anchors = mark_exercises(nb)
    for cell in nb.cells:
        if cell.cell_type == "markdown":
            cell.source = link_course_files(cell.source, targets)
    body, resources = _exporter().from_notebook_node(
        nb, resources={"output_files_dir": f"{stem}_files", "unique_key": stem})
    return f'<div class="jp-Notebook">{body}</div>', resources.get("outputs", {}), anchors


def render_markdown(markdown: str, targets: dict[str, str]) -> str:
    """A markdown file as HTML (headings anchored, math left to MathJax), code spans linked."""
    from nbconvert.filters.markdown_mistune import markdown2html_mistune

    body = markdown2html_mistune(link_course_files(markdown, targets))
    return f'<div class="jp-RenderedHTMLCommon jp-RenderedMarkdown">{body}</div>'


def write_static(static: Path) -> list[str]:
    """Copies the stylesheets and MathJax into ``static``; returns the stylesheets in load order."""
    import jupyter_server_mathjax
    from nbconvert.preprocessors import CSSHTMLHeaderPreprocessor
    from pygments.formatters import HtmlFormatter

    lab = next(Path(p) / "static" for p in _exporter().template_paths if (Path(p) / "static" / "index.css").is_file())
    shutil.copytree(Path(jupyter_server_mathjax.__file__).parent / "static", static / "mathjax")
    for name in ("index.css", "theme-light.css"):
        shutil.copy(lab / name, static / f"jupyterlab-{name}")
    style = CSSHTMLHeaderPreprocessor().style  # the code colours nbconvert's own pages use
    (static / "pygments.css").write_text(HtmlFormatter(style=style).get_style_defs(".highlight"), encoding="utf-8")
    for name in ("site.css", "mathjax-config.js"):
        shutil.copy(_STATIC / name, static / name)
    return ["jupyterlab-index.css", "jupyterlab-theme-light.css", "pygments.css", "site.css"]


def _prepare_out(out: Path) -> Path:
    """Checks that ``out`` may be (re)written; returns an empty build folder beside it."""
    out = out.resolve()
    notebooks_dir = exercises.NOTEBOOKS_DIR
    if out == notebooks_dir or notebooks_dir in out.parents or out in notebooks_dir.parents:
        raise ValueError(f"--out must not be {notebooks_dir}, inside it or above it; got {out}")
    if out.exists() and not (out / MARKER).is_file() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out} exists and is not an empty folder or a site built by this command "
                         f"(no {MARKER} file in it); choose a new folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    build = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    build.chmod(0o755)  # mkdtemp's folder is private; a site is for everyone to read
    return build


def build_site(out: Path, notebooks: list[Path], timeout: int = 900, log=sys.stderr) -> list[Path]:
    """Executes ``notebooks`` (in the given order) and writes the site into ``out``.

    Args:
        out: the site's folder: new, empty, or a site this function built before (replaced).
        notebooks: course notebooks (``.ipynb``), each run with its own folder as working directory.
        timeout: seconds a single cell may run.

    Returns:
        the HTML pages written, index first.

    Raises:
        ValueError: ``out`` is the notebooks folder or holds other files, a notebook is missing,
            two share a name (or take a page's: index, instructors), or ``timeout`` is not positive.
        NotebookFailed: a cell of a notebook failed (the site is not written).
    """
    notebooks = [Path(p) for p in notebooks]
    if timeout <= 0:
        raise ValueError(f"timeout (--timeout) must be > 0 seconds, got {timeout}")
    missing = [str(p) for p in notebooks if not p.is_file() or p.suffix != ".ipynb"]
    if missing or not notebooks:
        raise ValueError(f"notebooks must be existing .ipynb files, got {missing or 'none'}")
    stems = [p.stem for p in notebooks]
    if len(set(stems)) != len(stems) or {"index", "instructors"} & set(stems):
        raise ValueError(f"notebooks need distinct names other than index and instructors, got {stems}")
    out = Path(out).resolve()
    build = _prepare_out(out)
    try:
        executed = []
        with _one_thread_by_default():
            for path in notebooks:
                start = time.perf_counter()
                try:
                    executed.append(exercises.execute(path, timeout=timeout, allow_errors=False))
                except CellExecutionError as error:
                    raise NotebookFailed(f"{path}: a cell failed, the site was not written\n{error}") from error
                print(f"executed {path.name} in {time.perf_counter() - start:.0f} s", file=log, flush=True)
        pages = [Page(p.stem, notebook_title(nb, p.stem)) for p, nb in zip(notebooks, executed)]
        targets = {f"{p.stem}.ipynb": f"{p.stem}.html" for p in pages}
        targets.update({"README.md": "index.html", "INSTRUCTORS.md": "instructors.html"})
        (build / "_static").mkdir()
        layout = {"stylesheets": write_static(build / "_static"), "pages": pages,
                  "built": time.strftime("%Y-%m-%d %H:%M")}

        exercise_links = {}
        for i, (page, nb) in enumerate(zip(pages, executed)):
            body, figures, anchors = render_notebook(nb, page.stem, targets)
            exercise_links.update({id_: f"{page.stem}.html#{a}" for id_, a in anchors.items()})
            for name, data in figures.items():
                (build / name).parent.mkdir(parents=True, exist_ok=True)
                (build / name).write_bytes(data)
            _write_page(build / f"{page.stem}.html", layout, page.short_title, page.stem, body,
                        prev=pages[i - 1] if i else None, next=pages[i + 1] if i + 1 < len(pages) else None)
        for name, stem, title, links in (("README.md", "index", "minic3dm: the course", targets),
                                         ("INSTRUCTORS.md", "instructors", "Instructor guide",
                                          {**targets, **exercise_links})):
            body = render_markdown((exercises.NOTEBOOKS_DIR / name).read_text(encoding="utf-8"), links)
            _write_page(build / f"{stem}.html", layout, title, stem, body)
        (build / MARKER).write_text("written by python -m minic3dm.course site; the folder is replaced on rebuild\n")
        if out.exists():
            shutil.rmtree(out)
        build.rename(out)
    finally:
        shutil.rmtree(build, ignore_errors=True)
    return [out / "index.html", out / "instructors.html"] + [out / f"{p.stem}.html" for p in pages]


@contextlib.contextmanager
def _one_thread_by_default():
    """Kernels started inside inherit ``OMP_NUM_THREADS=1`` unless the caller's environment sets it.

    On two cores shared with other jobs, torch's two threads wait for each other, and a notebook
    runs several times slower than with one (``benchmarks/RESULTS.md``, "Design choices").
    """
    before = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = before or "1"
    try:
        yield
    finally:
        if before is None:
            del os.environ["OMP_NUM_THREADS"]


def _write_page(path: Path, layout: dict, title: str, current: str, content: str, prev=None, next=None) -> None:
    path.write_text(PAGE.render(title=title, current=current, content=Markup(content),
                                prev=prev, next=next, **layout), encoding="utf-8")


def default_notebooks() -> list[Path]:
    """The course notebooks, ``notebooks/NN_*.ipynb``, in order."""
    return sorted(exercises.NOTEBOOKS_DIR.glob("[0-9][0-9]_*.ipynb"))
