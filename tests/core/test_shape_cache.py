"""Per-shape set-ups are kept within a memory budget, least recently used dropped first."""

import pytest

import core
from core.forward.shape_cache import SHAPE_CACHE, ShapeCache, qp_size
from core.forward.solvers.shape_solvers import solvers_for
from core.model.scenario import as_scenario, game_shape
from tests.builders import modified, paper_scenario

MB = 2**20


def test_entries_beyond_the_budget_are_dropped_least_recently_used_first():
    cache = ShapeCache(budget_mb=1.0)
    built = []

    def build(name):
        built.append(name)
        return object()

    a = cache.get("a", lambda: build("a"), 400_000)
    cache.get("b", lambda: build("b"), 400_000)
    assert cache.get("a", lambda: build("a again"), 400_000) is a  # a hit, and now the most recent
    cache.get("c", lambda: build("c"), 400_000)  # 1.2 MB > 1 MB: b, the least recently used, goes
    assert len(cache) == 2 and cache.used_bytes == 800_000
    cache.get("b", lambda: build("b again"), 400_000)
    assert built == ["a", "b", "c", "b again"]


def test_the_newest_entry_stays_even_when_it_alone_exceeds_the_budget():
    cache = ShapeCache(budget_mb=1.0)
    cache.get("small", object, 100_000)
    huge = cache.get("huge", object, 5 * MB)
    assert len(cache) == 1 and cache.get("huge", object, 5 * MB) is huge


def test_solvers_are_rebuilt_after_eviction_and_answer_the_same(monkeypatch):
    monkeypatch.setattr(SHAPE_CACHE, "budget_bytes", SHAPE_CACHE.budget_bytes)
    scenario = paper_scenario()
    reference = core.solve(scenario)
    first = solvers_for(game_shape(as_scenario(scenario)))
    SHAPE_CACHE.set_budget_mb(16.0)
    for steps in (300, 301, 302):  # ~50 MB each by estimate: each pushes the older ones out
        shape = game_shape(as_scenario(modified(scenario, steps=steps, dt_s=220.0 / steps)))
        solvers_for(shape)
        assert SHAPE_CACHE.used_bytes <= max(16 * MB, 10_000 * qp_size(shape))
    assert solvers_for(game_shape(as_scenario(scenario))) is not first  # evicted, then built anew
    again = core.solve(scenario)
    assert again.status == "solved"
    assert again.diagnostics.objective == pytest.approx(reference.diagnostics.objective, rel=1e-9)
