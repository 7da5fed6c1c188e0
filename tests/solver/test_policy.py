"""Policies on the user's terms (solver/queries/policy.py): option usage as structured values and as the
library's "mode:t" view, lookups and tables, on a policy written by hand (the counts are counted here)."""

from __future__ import annotations

import numpy as np

from solver import build_capture
from solver.model.gridworld import CaptureSpec
from solver.queries.policy import OptionPolicy, OptionUsage

MODEL = build_capture(CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2),)))
OPTIONS = (("f1", 1), ("f1", 2), ("f:x", 1))  # a mode name may contain ':'


def _policy() -> OptionPolicy:
    S = MODEL.n_states
    choice = np.zeros(S, dtype=int)
    choice[: S // 2] = 2  # the first half of the states take option 2, the rest option 0; option 1 is unused
    choice[MODEL.terminal] = -1
    return OptionPolicy(MODEL, OPTIONS, choice)


def test_usage_items_count_each_chosen_option_in_option_order() -> None:
    pol = _policy()
    live = ~MODEL.terminal
    first = np.zeros(MODEL.n_states, dtype=bool)
    first[: MODEL.n_states // 2] = True
    n2, n0 = int((first & live).sum()), int((~first & live).sum())
    assert pol.usage_items() == (OptionUsage("f1", 1, n0), OptionUsage("f:x", 1, n2))
    assert pol.usage_items()[1]._asdict() == {"mode": "f:x", "t": 1, "decision_states": n2}
    assert pol.usage() == {"f1:1": n0, "f:x:1": n2}  # the view for people, formatted from the items


def test_lookup_and_table_speak_the_models_values() -> None:
    pol = _policy()
    rows = pol.table(limit=3)
    assert len(rows) == 3
    for row in rows:
        state = row.pop("state")
        assert pol.lookup(state) == row
        assert row in ({"mode": "f:x", "t": 1}, {"mode": "f1", "t": 1})
    terminal = int(np.flatnonzero(MODEL.terminal)[0])
    assert pol.at_index(terminal) == {"terminal": True}
