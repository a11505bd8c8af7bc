"""erl.experiments.statements: the verdicts on hand-made estimates, where CIs lie apart, and the
rows judged from a success table and a final evaluation."""

from __future__ import annotations

import pytest

from erl.experiments.statements import PAPER, Estimate, apart_from, judge, judge_end_velocity, verdict

ROLES = {"BBRL": "bbrl", "TCE": "tce", "BMP": "bmp", "ProDMP": "prodmp"}


@pytest.mark.parametrize("a, b, ahead, comparable", [
    ((0.8, 0.7, 0.9), (0.5, 0.4, 0.6), "yes (CIs apart)", "yes, and ahead (CIs apart)"),
    ((0.6, 0.5, 0.7), (0.5, 0.4, 0.65), "not shown: ahead, CIs overlap", "yes (CIs overlap)"),
    ((0.5, 0.4, 0.65), (0.6, 0.5, 0.7), "not shown: behind, CIs overlap", "yes (CIs overlap)"),
    ((0.3, 0.2, 0.4), (0.6, 0.5, 0.7), "no: reversed (CIs apart)", "no: behind (CIs apart)"),
    ((0.5, 0.4, 0.6), (0.5, 0.45, 0.55), "not shown: level, CIs overlap", "yes (CIs overlap)"),
    ((0.5, 0.4, 0.6), (0.6, 0.6, 0.6), "not shown: behind, CIs overlap", "yes (CIs overlap)"),  # touching is not apart
])
def test_verdicts(a, b, ahead, comparable):
    a, b = Estimate(*a, seeds=4), Estimate(*b, seeds=4)
    assert verdict("ahead", a, b) == ahead and verdict("comparable", a, b) == comparable


def test_one_seed_says_only_which_mean_is_ahead():
    one, four = Estimate(0.9, 0.9, 0.9, 1), Estimate(0.1, 0.05, 0.15, 4)
    assert verdict("ahead", one, four) == "ahead on one seed (no CI)"
    assert verdict("comparable", four, one) == "behind on one seed (no CI)"
    with pytest.raises(ValueError, match="kind must be 'ahead' or 'comparable', got 'beats'"):
        verdict("beats", one, four)


def _curve(points):
    return [{"interactions": x, "ci95_low": lo, "ci95_high": hi} for x, lo, hi in points]


def test_apart_from_is_where_the_cis_part_for_good():
    low = _curve([(x, 0.0, 0.1) for x in (1, 2, 3, 4, 5)])
    high = _curve([(1, 0.2, 0.3), (2, 0.05, 0.3), (3, 0.2, 0.3), (4, 0.2, 0.3), (5, 0.11, 0.3)])
    assert apart_from(high, low) == 3  # apart at 1, touching at 2, apart from 3 on
    assert apart_from(high[:4] + _curve([(5, 0.1, 0.3)]), low) is None  # not apart at the end
    assert apart_from(low, high) is None
    assert apart_from(high, low[1:]) == 3  # only the shared points count


def _table(values):
    """Success-table rows from ``{(algo, mp): {target: (mean, lo, hi)}}``, 4 seeds each."""
    return [{"algo": algo, "mp": mp, "target": t, "interactions": int(t) + 800, "mean": m, "ci95_low": lo,
             "ci95_high": hi, "num_seeds": 4} for (algo, mp), at in values.items() for t, (m, lo, hi) in at.items()]


def test_judge_reads_each_statement_at_its_points():
    table = _table({("bbrl", "bmp"): {1e6: (0.1, 0.0, 0.2), 3e6: (0.5, 0.4, 0.6), 5e6: (0.7, 0.6, 0.8)},
                    ("bbrl", "prodmp"): {1e6: (0.1, 0.0, 0.2), 3e6: (0.3, 0.2, 0.4), 5e6: (0.5, 0.4, 0.55)},
                    ("tce", "bmp"): {1e6: (0.2, 0.1, 0.3), 3e6: (0.7, 0.6, 0.8), 5e6: (0.8, 0.7, 0.9)},
                    ("tce", "prodmp"): {1e6: (0.4, 0.35, 0.45), 3e6: (0.6, 0.5, 0.7), 5e6: (0.75, 0.65, 0.85)}})
    final = [{"mode": "tce_bmp", "seeds": 4, "episodes_per_seed": 256, "success_rate": 0.9, "success_ci95_low": 0.88,
              "success_ci95_high": 0.92},
             {"mode": "tce_prodmp", "seeds": 4, "episodes_per_seed": 256, "success_rate": 0.8, "success_ci95_low": 0.78,
              "success_ci95_high": 0.82}]
    rows = judge(ROLES, table, final=final)
    got = {(r["statement"], r["claim"], r["where"]): r["verdict"] for r in rows}
    assert got == {
        ("a", "under BBRL, BMP beats ProDMP", "training evaluation at 5,000,800"): "yes (CIs apart)",
        ("b", "with BMP, TCE beats BBRL", "training evaluation at 5,000,800"): "not shown: ahead, CIs overlap",
        ("b", "with ProDMP, TCE beats BBRL", "training evaluation at 5,000,800"): "yes (CIs apart)",
        ("c", "under TCE, ProDMP grows faster early", "training evaluation at 1,000,800"): "yes (CIs apart)",
        ("c", "under TCE, ProDMP grows faster early", "training evaluation at 3,000,800"): "not shown: behind, CIs overlap",
        ("d", "under TCE, BMP ends comparable to ProDMP", "training evaluation at 5,000,800"): "yes (CIs overlap)",
        ("d", "under TCE, BMP ends comparable to ProDMP", "final checkpoints, 256 contexts per seed"):
            "yes, and ahead (CIs apart)",
    }
    d_final = next(r for r in rows if r["statement"] == "d" and r["where"].startswith("final"))
    assert (d_final["first"], d_final["first_mean"], d_final["second"], d_final["second_ci95_high"]) == \
        ("tce+bmp", 0.9, "tce+prodmp", 0.82)


def test_one_seed_has_no_apart_from():
    table = [{**r, "num_seeds": 1} for r in _table({("bbrl", "bmp"): {5e6: (0.8, 0.8, 0.8)},
                                                     ("bbrl", "prodmp"): {5e6: (0.5, 0.5, 0.5)}})]
    curves = [{"algo": a, "mp": m, "interactions": 5_000_800, "ci95_low": v, "ci95_high": v}
              for (a, m), v in ((("bbrl", "bmp"), 0.8), (("bbrl", "prodmp"), 0.5))]
    (row,) = judge(ROLES, table, curves)
    assert row["verdict"] == "ahead on one seed (no CI)" and "apart_from" not in row


def test_a_sweep_without_bbrl_judges_only_tces_statements_and_roles_must_be_mapped():
    table = _table({("tce", "bmp"): {1e6: (0.2, 0.1, 0.3), 5e6: (0.8, 0.7, 0.9)},
                    ("tce", "prodmp"): {1e6: (0.1, 0.0, 0.15), 5e6: (0.75, 0.65, 0.85)}})
    assert {r["statement"] for r in judge(ROLES, table)} == {"c", "d"}
    assert len(PAPER) == 5
    with pytest.raises(KeyError, match=r"roles \['ProDMP'\] are not mapped"):
        judge({k: v for k, v in ROLES.items() if k != "ProDMP"}, table)


def test_end_velocity():
    yes = judge_end_velocity({"bmp": {"end_vel": 0.0}, "prodmp": {"end_vel": -0.165}}, ROLES)
    assert yes["verdict"] == "yes" and (yes["first_mean"], yes["second_mean"]) == (0.0, -0.165)
    assert judge_end_velocity({"bmp": {"end_vel": 1e-3}, "prodmp": {"end_vel": -0.165}}, ROLES)["verdict"] == "no"
    assert judge_end_velocity({"bmp": {"end_vel": 0.0}, "prodmp": {"end_vel": 0.0}}, ROLES)["verdict"] == "no"
    assert judge_end_velocity({"bmp": {"end_vel": 0.0}}, ROLES) is None
