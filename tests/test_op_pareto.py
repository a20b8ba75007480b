"""OP-Pareto (Definition 2) on hand-made cases, the front ranking and the top-K retention."""

import numpy as np

from oprl_cli.balance.op_pareto import dominance_matrix, front_ranks, op_pareto_dominates, pareto_dominates, top_k


def test_pareto_dominance_semantics():
    assert pareto_dominates(np.array([2, 1]), np.array([1, 1]))
    assert not pareto_dominates(np.array([1, 1]), np.array([1, 1]))  # equal: no dominance
    assert not pareto_dominates(np.array([2, 0]), np.array([1, 1]))  # incomparable


def test_absolute_dominance_beats_pareto_incomparability():
    more_main_less_aux = np.array([3.0, 0.0])
    less_main_more_aux = np.array([2.0, 9.0])
    assert not pareto_dominates(more_main_less_aux, less_main_more_aux)
    assert op_pareto_dominates(more_main_less_aux, less_main_more_aux)
    assert not op_pareto_dominates(less_main_more_aux, more_main_less_aux)


def test_equal_main_falls_back_to_pareto_on_auxiliaries():
    a, b, c = np.array([2, 3, 1]), np.array([2, 2, 1]), np.array([2, 1, 5])
    assert op_pareto_dominates(a, b) and not op_pareto_dominates(b, a)
    assert not op_pareto_dominates(a, c) and not op_pareto_dominates(c, a)  # incomparable
    assert not op_pareto_dominates(a, a)


def test_dominance_matrix_matches_pairwise_definition():
    rng = np.random.default_rng(0)
    returns = rng.integers(0, 4, size=(40, 3)).astype(float)
    d = dominance_matrix(returns)
    for i in range(len(returns)):
        for j in range(len(returns)):
            assert d[i, j] == op_pareto_dominates(returns[i], returns[j])
    # strict partial order: irreflexive, antisymmetric, transitive
    assert not d.diagonal().any()
    assert not (d & d.T).any()
    assert not ((d.astype(int) @ d.astype(int) > 0) & ~d).any()


def test_fronts_sort_by_main_then_auxiliary_pareto_fronts():
    returns = np.array([[3, 0], [2, 5], [2, 1], [3, 0], [2, 4], [1, 9]], dtype=float)
    ranks = front_ranks(dominance_matrix(returns))
    # [3,0] twice share front 0; [2,5] is front 1; [2,4] then [2,1] below it; [1,9] last
    assert ranks.tolist() == [0, 1, 3, 0, 2, 4]


def test_top_k_keeps_the_best_and_cuts_the_last_front_by_recency():
    returns = np.array([[1, 0], [3, 1], [3, 2], [2, 0], [3, 2]], dtype=float)
    age = np.array([4, 3, 2, 1, 0])  # index 4 is the newest
    # front 0 = {2, 4} (equal returns), front 1 = {1}, front 2 = {3}, front 3 = {0}
    assert top_k(returns, 3, age).tolist() == [1, 2, 4]
    assert top_k(returns, 1, age).tolist() == [4]
    assert top_k(returns, 4, age).tolist() == [1, 2, 3, 4]
