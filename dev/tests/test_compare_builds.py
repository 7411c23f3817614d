"""dev/compare_builds.py: its arguments, its summary and its per-build child process (the
wheel builds themselves take minutes and are exercised by running the script)."""

import argparse
import math
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import compare_builds as cb  # noqa: E402


def test_then_pairs_parse_and_malformed_ones_are_named():
    assert cb.parse_then(["ad8243f=1.093e7", "v1=5e6"]) == {"ad8243f": 1.093e7, "v1": 5e6}
    for bad in ["ad8243f", "ad8243f=", "=1e7", "ad8243f=fast", "ad8243f=-1", "ad8243f=nan", "ad8243f=inf"]:
        with pytest.raises(SystemExit, match=f"--then: .*got '{bad}'"):
            cb.parse_then([bad])


def test_summary_takes_medians_of_per_round_ratios_and_skips_failed_rounds():
    runs = {
        cb.INSTALLED: [2.0, 4.0, 3.0, 8.0],
        "rev": [1.0, 2.0, "exit 1: boom", 2.0],
        "vmas": [0.1, 0.2, 0.1, 0.5],
    }
    rows = {r["build"]: r for r in cb.summarise(runs, {"rev": 10.0})}
    # Ratios per round 2, 2, (skipped), 4: median 2, not the ratio of the medians (3 / 2).
    assert rows["rev"]["installed_over_this"] == 2.0
    assert rows["rev"]["median"] == 2.0
    assert rows["rev"]["installed_projected"] == 20.0
    assert rows["vmas"]["installed_over_this"] == 20.0
    assert "installed_projected" not in rows["vmas"]
    args = argparse.Namespace(workload="paper_fig1_v0", policy="random", b=8, threads=1, rounds=4)
    text = cb.table(list(rows.values()), args)
    assert "| rev | 1, 2, error, 2 | 2 | 2 | 20 (where it measured 10) |" in text
    assert "error: exit 1: boom" in text


def _args(**kw):
    base = dict(workload="paper_fig1_v0", policy="random", b=8, threads=1, min_time=0.02)
    return argparse.Namespace(**{**base, **kw})


def test_the_installed_build_is_measured_in_a_child_process():
    r = cb.measure("workload", None, _args())
    assert isinstance(r, float) and math.isfinite(r) and r > 0, r


def test_a_build_that_cannot_be_imported_is_an_error_row_not_a_crash(tmp_path):
    pkg = tmp_path / "pkg_broken" / "formation_gym"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("raise ImportError('this build is broken')\n")
    r = cb.measure("workload", str(tmp_path / "pkg_broken"), _args())
    assert isinstance(r, str) and "this build is broken" in r, r


def test_an_unknown_workload_is_an_error_row(tmp_path):
    r = cb.measure("workload", None, _args(workload="no_such_workload_v0"))
    assert isinstance(r, str) and "no_such_workload_v0" in r, r


def test_an_unknown_revision_is_refused_before_anything_is_built(tmp_path):
    with pytest.raises(SystemExit, match="revs: 'no-such-rev-0123' is not a commit"):
        cb.main(["no-such-rev-0123", "--keep", str(tmp_path / "scratch")])
    assert not (tmp_path / "scratch").exists()


def test_a_projection_for_a_revision_not_compared_is_refused():
    with pytest.raises(SystemExit, match="--then: 'v2' is not among the revisions compared"):
        cb.main(["v1", "--then", "v2=1e7"])


def test_a_revision_named_like_a_row_is_refused():
    for name in ("installed", "vmas"):
        with pytest.raises(SystemExit, match=f"revs: '{name}' names a row"):
            cb.main([name])
