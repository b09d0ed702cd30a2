"""Known answers of the codebook statistics on assignments written by the test (no model)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geomola.eval import codebook_stats as cs


def test_perplexity_uniform_is_codebook_size_and_constant_is_one():
    K = 16
    uniform = np.repeat(np.arange(K), 5)[:, None]
    counts = cs.usage_counts(uniform, K)[0]
    assert cs.perplexity(counts) == pytest.approx(K)
    assert cs.utilisation(counts) == 1.0 and cs.dead_codes(counts) == []
    constant = np.full((40, 1), 3)
    counts = cs.usage_counts(constant, K)[0]
    assert cs.perplexity(counts) == pytest.approx(1.0)
    assert cs.utilisation(counts) == pytest.approx(1 / K)
    assert cs.dead_codes(counts) == [i for i in range(K) if i != 3]


def test_perplexity_of_two_codes_three_to_one():
    # p = (3/4, 1/4): H = -(.75 ln .75 + .25 ln .25)
    counts = np.array([3, 1, 0, 0])
    h = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25))
    assert cs.entropy(counts) == pytest.approx(h)
    assert cs.perplexity(counts) == pytest.approx(math.exp(h))


def test_usage_counts_per_position_and_range_check():
    codes = np.array([[0, 1], [0, 2], [1, 2]])
    np.testing.assert_array_equal(cs.usage_counts(codes, 3), [[2, 1, 0], [0, 1, 2]])
    with pytest.raises(ValueError, match=r"\[0, 2\)"):
        cs.usage_counts(codes, 2)


def test_top_tuples_counts_and_cumulative_coverage():
    codes = np.array([[1, 1]] * 5 + [[0, 2]] * 3 + [[2, 0]] * 2)
    distinct, top = cs.top_tuples(codes, k=2)
    assert distinct == 3
    assert [t.codes for t in top] == [[1, 1], [0, 2]]
    assert [t.count for t in top] == [5, 3]
    assert [t.cumulative for t in top] == pytest.approx([0.5, 0.8])
    uniq, labels, counts = cs.tuple_labels(codes)
    np.testing.assert_array_equal(uniq[labels], codes)
    assert counts.tolist() == [5, 3, 2]


def test_nmi_identical_is_one_and_relabelled_is_one():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 5, 1000)
    assert cs.normalized_mutual_information(a, a) == pytest.approx(1.0)
    perm = np.array([3, 0, 4, 1, 2])
    assert cs.normalized_mutual_information(a, perm[a]) == pytest.approx(1.0)
    assert cs.normalized_mutual_information(np.zeros(10), np.zeros(10)) == 1.0
    assert cs.normalized_mutual_information(a[:10], np.zeros(10)) == 0.0


def test_nmi_independent_is_near_zero_on_a_large_sample():
    rng = np.random.default_rng(1)
    n = 200_000
    codes, tasks = rng.integers(0, 8, n), rng.integers(0, 4, n)
    nmi = cs.normalized_mutual_information(codes, tasks)
    # plug-in bias ~ (8-1)(4-1)/(2n) nats over mean entropy ~ (ln 8 + ln 4)/2
    assert nmi < 1e-3
    assert cs.chance_nmi(codes, tasks, permutations=2) < 1e-3


def test_nmi_hand_computed_value():
    # a = (0,0,1,1), b = (0,1,1,1): H(a)=ln2, H(b)=H(1/4), I = H(b) - H(b|a) = H(1/4) - 0.5 ln 2
    a, b = np.array([0, 0, 1, 1]), np.array([0, 1, 1, 1])
    hb = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    mi = hb - 0.5 * math.log(2)
    assert cs.mutual_information(a, b) == pytest.approx(mi)
    assert cs.normalized_mutual_information(a, b) == pytest.approx(mi / (0.5 * (math.log(2) + hb)))


def test_codebook_stats_task_codes_vs_motion_codes():
    """Position 0 encodes the task, position 1 is random: NMI tells them apart, beside its chance level."""
    rng = np.random.default_rng(2)
    n = 4000
    tasks = np.array(["push", "lift", "open"])[rng.integers(0, 3, n)]
    task_code = {"push": 5, "lift": 9, "open": 2}
    codes = np.stack([np.array([task_code[t] for t in tasks]), rng.integers(0, 16, n)], 1)
    stats = cs.codebook_stats(codes, tasks, num_codes=16)
    info = {t.labeling: t for t in stats.task_information}
    assert info["position 0"].nmi == pytest.approx(1.0)
    assert info["position 1"].nmi < 0.01 and info["position 1"].nmi == pytest.approx(
        info["position 1"].nmi_chance, abs=0.005
    )
    assert info["tuple"].nmi > info["tuple"].nmi_chance + 0.3
    assert stats.positions[0].perplexity == pytest.approx(3.0, rel=0.02)
    assert stats.positions[0].dead_codes == [i for i in range(16) if i not in (2, 5, 9)]
    assert sorted(stats.tasks) == ["lift", "open", "push"]
    push = np.array(stats.task_counts["push"])
    assert push.shape == (2, 16) and push[0, 5] == (tasks == "push").sum() and push[0].sum() == push[0, 5]


def test_single_task_has_no_task_information():
    codes = np.array([[0, 1], [1, 1], [2, 0]])
    info = cs.task_information(codes, ["open"] * 3)
    assert [t.labeling for t in info] == ["position 0", "position 1", "tuple"]
    assert all(math.isnan(t.nmi) and math.isnan(t.nmi_chance) for t in info)
