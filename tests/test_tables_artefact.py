"""The committed ``benchmarks/tables.json`` is what ``reproduce_tables.py --results`` writes and reports.

Notebook 08 loads that file to show what each loss buys over several seeds; these tests check that
it is a full run of the script's default settings (not ``--quick``), that every row the script
computes is there, and that the Table 1 it holds is, line for line, the one in ``RESULTS.md``.
"""
import json
import math
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import reproduce_tables as T  # noqa: E402
from minic3dm.evaluate import protocol as P  # noqa: E402


@pytest.fixture(scope="module")
def tables():
    return json.loads((BENCH / T.TABLES_JSON).read_text())


def test_is_a_full_run_of_the_default_settings(tables):
    s = T.Settings()
    assert not tables["quick"]
    assert tables["command"].startswith("python benchmarks/reproduce_tables.py")
    assert "--quick" not in tables["command"]
    assert (tables["steps"], tables["seeds"], tables["categories"]) == (s.steps, list(s.seeds), list(s.categories))
    assert sorted((j["category"], j["seed"]) for j in tables["jobs"]) == sorted(
        (c, seed) for c in s.categories for seed in s.seeds)


def test_every_row_the_script_computes(tables):
    for job in tables["jobs"]:
        assert list(job["table1"]) == T.variants(job["category"])
        methods = [row["method"] for row in job["table2"]]
        for method in (P.C3DM, *T.USER_BASELINES, P.TEMPLATE_PRED, P.TEMPLATE_TRUE):
            assert method in methods, (job["category"], job["seed"], method)
        for row in job["table1"].values():
            assert row["steps"] == tables["steps"]
            for metric in ("d_depth", "d_pcl", "kappa err"):
                assert math.isfinite(row[metric]) and row[metric] >= 0


def test_results_page_reports_the_same_table(tables):
    """RESULTS.md's Table 1 and its commit are the ones of the committed rows."""
    page = (BENCH / "RESULTS.md").read_text()
    section = page.split(T.SECTION, 1)[1].split("\n## ", 1)[0]
    for line in T.table1(tables["jobs"], T.Settings()).splitlines():
        assert line in section, line
    assert f"- commit {tables['commit']}," in section
