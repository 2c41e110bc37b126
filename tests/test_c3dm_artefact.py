"""The committed ``benchmarks/c3dm_car.json`` is what ``bench_c3dm.py --results`` writes and reports.

Notebook 08 loads that file to show what the perceptual term buys on a trained car; these tests check
that it holds runs of the car recipe at its own step budget, a full run and a "no percep" run on at
least three common seeds, and that its runs are, line for line, the table of ``RESULTS.md``'s section.
"""
import json
import math
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import bench_c3dm as B  # noqa: E402
from minic3dm import recipes  # noqa: E402
from minic3dm.evaluate import protocol as P  # noqa: E402


@pytest.fixture(scope="module")
def runs():
    return json.loads((BENCH / B.RUNS_JSON.format(category="car")).read_text())


def test_is_the_car_recipe_at_its_step_budget(runs):
    assert runs["command"].startswith("python benchmarks/bench_c3dm.py --category car")
    for override in ("--steps", "--minutes", "--n-train", "--n-basis", "--fresh-pool", "--fresh-every",
                     "--predict-refine-steps", "--image-size"):
        assert override not in runs["command"], override  # the recipe as it is, not a variant of it
    assert runs["category"] == "car" and runs["steps"] == recipes.get("car").steps
    for run in runs["runs"]:
        assert run["steps"] == runs["steps"], (run["variant"], run["seed"])  # no wall-clock budget cut a run short


def test_full_and_no_percep_on_three_common_seeds(runs):
    seeds = {v: {r["seed"] for r in runs["runs"] if r["variant"] == v} for v in ("full", "no percep")}
    assert seeds["full"] == set(runs["seeds"]) and seeds["no percep"] == set(runs["ablation_seeds"])
    assert seeds["no percep"] <= seeds["full"] and len(seeds["no percep"]) >= 3  # every ablation run has its pair
    for run in runs["runs"]:
        methods = [row["method"] for row in run["rows"]]
        assert methods[0] == P.C3DM
        for method in (P.HULL, P.ELLIPSOID, P.TEMPLATE_PRED, P.TEMPLATE_TRUE):
            assert method in methods, (run["variant"], run["seed"], method)
        for metric in ("d_depth", "d_pcl", "kappa err"):
            assert math.isfinite(run["rows"][0][metric]) and run["rows"][0][metric] >= 0


def test_results_page_reports_the_same_runs(runs):
    """The section's tables are, line for line, the script's tables of the committed rows, and nothing more."""
    page = (BENCH / "RESULTS.md").read_text()
    section = page.split(B.SECTION.format(category="car"), 1)[1].split("\n## ", 1)[0]
    tables = B.tables("car", [(r["variant"], r, r["rows"]) for r in runs["runs"]])
    assert [line for line in section.splitlines() if line.startswith("|")] == [
        line for line in tables.splitlines() if line.startswith("|")]
    assert f"- commit {runs['commit']}," in section
    assert f"- command: `{runs['command']}`" in section
