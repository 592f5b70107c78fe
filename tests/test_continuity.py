"""Continuity at chunk boundaries (what real-time chunking promises a robot): where a new chunk takes over,
and how much the executed action changes there against inside a chunk (sample.boundary_continuity)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import grounded, make_model
from policy import TBDPolicy
from sample import boundary_continuity, evaluate


@settings(max_examples=30)
@given(st.data())
def test_a_plan_that_changes_only_at_chunk_starts_has_no_change_inside_and_its_jumps_at_them(data):
    period = data.draw(st.integers(2, 5), label="steps a chunk")      # 1: no step inside
    episodes = data.draw(st.lists(st.integers(period + 1, 20), min_size=1, max_size=4), label="lengths")
    boundaries = list(range(period, 20, period))
    actions, jumps, largest = [], [], []
    for T in episodes:
        values = data.draw(st.lists(st.floats(-1, 1), min_size=T // period + 1, max_size=T // period + 1))
        a = np.array([[values[t // period], 0.0] for t in range(T)])         # constant within a chunk
        actions.append(a)
        own = [abs(a[b, 0] - a[b - 1, 0]) for b in boundaries if b < T]
        jumps += own
        largest.append(max(own))
    r = boundary_continuity(actions, boundaries)
    assert r["inner_change"] == 0.0
    assert r["boundary_change"] == pytest.approx(np.mean(jumps))
    assert r["largest_boundary_change"] == pytest.approx(np.mean(largest))


def test_a_step_change_counts_at_the_boundary_it_falls_on_and_nowhere_else():
    a = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 5.0]])
    r = boundary_continuity([a], [2])
    assert r == {"boundary_change": 5.0, "inner_change": pytest.approx(1 / 3), "largest_boundary_change": 5.0}
    assert np.isnan(boundary_continuity([a], [])["boundary_change"])       # no boundary: nothing to average


@pytest.mark.parametrize("rtc", ["none", "naive", "rtc"])
@pytest.mark.parametrize("latency", [0, 1, 3])
def test_a_chunk_planned_at_step_t_takes_over_at_t_plus_latency_so_every_H_a_steps(rtc, latency):
    """The queue plans when `latency` actions are left, which run while the chunk is computed: a re-plan
    at step H_a - latency takes over at H_a, whatever the RTC rule (which only changes what it executes)."""
    policy = TBDPolicy(*grounded(make_model()), H_a=4, latency=latency, rtc=rtc)
    outcomes = {}
    evaluate(policy, [0, 1], outcomes=outcomes, max_steps=14)
    assert outcomes["boundaries"] == [b for b in (4, 8, 12, 16) if b - latency < 14]   # planned in time
    assert [len(a) for a in outcomes["actions"]] == [14, 14]                  # every executed action kept
    r = boundary_continuity(outcomes["actions"], outcomes["boundaries"])
    assert r["boundary_change"] > 0 and r["inner_change"] > 0                # an untrained plan moves


def test_the_continuity_figure_draws_one_episode_per_rule_with_its_chunk_starts(tmp_path):
    """docs/figures.py --continuity: the same held-out episode under naive switching and RTC, each with
    the steps at which its chunks take over (every H_a = 8 steps, the latency table's H_a)."""
    import os
    import sys
    from conftest import ROOT
    from conftest import grounding_of
    from tbd_checkpoint import save_checkpoint
    sys.path.insert(0, os.path.join(ROOT, "docs"))
    import figures
    model = make_model(N_b=64)
    save_checkpoint(tmp_path / "ckpt.pt", model, grounding_of(model))
    traces = figures.continuity_traces(tmp_path / "ckpt.pt", seed=0, latency=2)
    assert list(traces) == ["naive", "rtc"]
    for actions, boundaries in traces.values():
        assert actions.shape[1] == 2 and boundaries == list(range(8, 8 * len(boundaries) + 1, 8))
        assert boundaries[-1] - 2 < len(actions) <= boundaries[-1] + 8 - 2    # the last plan came in time
    figures.draw_continuity(traces, tmp_path / "c.png", "title")
    assert (tmp_path / "c.png").stat().st_size > 0


@pytest.mark.parametrize("latency", [0, 1, 3])
def test_a_chunks_side_of_the_obstacle_is_read_where_it_takes_over_not_where_it_was_planned(latency,
                                                                                          monkeypatch):
    """Detour world: the side a chunk passes on is its executed part laid from the agent's position at the
    step it takes over (t + latency), as the queued actions run first; read at the planning step, the
    path would start `latency` steps behind the agent."""
    import sample
    read_at = []
    side = sample.chunk_side
    record = lambda env, actions: read_at.append(env.t) or side(env, actions)      # the step it is read at
    monkeypatch.setattr(sample, "chunk_side", record)
    outcomes = {}
    evaluate(TBDPolicy(*grounded(make_model()), H_a=4, latency=latency, rtc="naive"), [0], outcomes=outcomes,
             world="detour", max_steps=14)
    assert read_at == [0] + [b for b in outcomes["boundaries"] if b < 14]
