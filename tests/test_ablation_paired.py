"""The paired hit-rate difference of visdyn_bridge.ablation (validate.sh's
summaries: a fine-tune against its start on the same seeds)."""

import pytest

from visdyn_bridge.ablation import paired_rate_difference
from visdyn_bridge.evaluation import Episode, EvaluationError


def ep(seed: int, hits: int) -> Episode:
    return Episode("privileged", "nominal", seed, "success", 5, 5, hits, 10.0)


def test_the_difference_is_per_seed_and_its_interval_holds_it():
    a = [ep(s, 1 if s < 20 else 0) for s in range(100)]
    b = [ep(s, 0) for s in range(100)]
    d, lo, hi = paired_rate_difference(a, b, lambda e: e.hits > 0)
    assert d == pytest.approx(0.2)
    assert 0.1 < lo < 0.2 < hi < 0.3
    # the same episodes: no difference, no spread
    assert paired_rate_difference(a, a, lambda e: e.hits > 0) == (0.0, 0.0, 0.0)
    # only the seeds both flew are paired
    d, _, _ = paired_rate_difference(a[:20], b, lambda e: e.hits > 0)
    assert d == pytest.approx(1.0)


def test_rows_without_a_common_seed_are_refused():
    with pytest.raises(EvaluationError, match="share no seeds"):
        paired_rate_difference([ep(1, 0)], [ep(2, 0)], lambda e: e.hits > 0)
