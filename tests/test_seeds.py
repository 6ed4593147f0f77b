"""Named random streams: the same name and indices give the same seed, anything else another."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tem_continual.errors import TemContinualError
from tem_continual.seeds import STREAMS, seed_for


def test_a_stream_gives_the_same_seed_for_the_same_run_and_index() -> None:
    assert seed_for("oh_finetune", 0, step=2) == seed_for("oh_finetune", 0, step=2)
    assert 0 <= seed_for("adapt", 5, step=1) < 2**31


def test_streams_runs_and_indices_do_not_collide() -> None:
    seeds = {seed_for(s, run, step=i) for s in STREAMS for run in range(3) for i in range(5)}
    assert len(seeds) == len(STREAMS) * 3 * 5


def test_stream_numbers_are_unique() -> None:
    assert len(set(STREAMS.values())) == len(STREAMS)
    assert not {1, 2} & set(STREAMS.values()), "1 and 2 are the data side's"


@given(name=st.text(max_size=20), seed=st.integers(-5, 2**40), step=st.integers(-3, 10))
def test_any_stream_request_gives_a_seed_or_names_its_error(name, seed, step) -> None:
    try:
        value = seed_for(name, seed, step=step)
    except TemContinualError as exc:
        assert str(exc)
        assert name not in STREAMS or seed < 0 or step < 0
    else:
        assert name in STREAMS and 0 <= value < 2**31


def test_an_unknown_stream_lists_the_known_ones() -> None:
    with pytest.raises(TemContinualError, match="oh_finetune"):
        seed_for("oh_finetuned", 0)
