"""ResumableSampler and split_episodes: determinism, DDP split, mid-epoch resume (known answers)."""

from __future__ import annotations

import pytest
import torch

from geomola.data.sampling import ResumableSampler, split_episodes
from geomola.errors import ConfigError


def test_permutation_is_seeded_per_epoch():
    a = ResumableSampler(10, seed=3, rank=0, world_size=1)
    b = ResumableSampler(10, seed=3, rank=0, world_size=1)
    assert list(a) == list(b)
    assert sorted(a) == list(range(10))
    expected = torch.randperm(10, generator=torch.Generator().manual_seed(3 + 2)).tolist()
    a.set_epoch(2)
    assert list(a) == expected
    a.set_epoch(0)
    assert list(a) != expected


def test_no_shuffle_is_identity():
    assert list(ResumableSampler(5, shuffle=False, rank=0, world_size=1)) == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("n,world", [(10, 3), (7, 2), (2, 4), (12, 4)])
def test_ranks_equal_counts_and_cover(n, world):
    shares = [list(ResumableSampler(n, seed=1, rank=r, world_size=world)) for r in range(world)]
    counts = {len(s) for s in shares}
    assert counts == {-(-n // world)}
    covered = [i for s in shares for i in s]
    assert set(covered) == set(range(n))
    assert len(covered) - n == (-n) % world  # only the wrap-around padding is repeated


def test_ranks_disjoint_without_padding_and_drop_last():
    shares = [set(ResumableSampler(12, seed=0, rank=r, world_size=3)) for r in range(3)]
    assert all(not (shares[i] & shares[j]) for i in range(3) for j in range(i + 1, 3))
    dropped = [list(ResumableSampler(10, seed=0, rank=r, world_size=3, drop_last=True)) for r in range(3)]
    assert [len(d) for d in dropped] == [3, 3, 3]
    flat = [i for d in dropped for i in d]
    assert len(set(flat)) == 9


def test_padding_wraps_from_start_of_permutation():
    s0 = ResumableSampler(3, shuffle=False, rank=0, world_size=2)
    s1 = ResumableSampler(3, shuffle=False, rank=1, world_size=2)
    assert list(s0) == [0, 2] and list(s1) == [1, 0]


def test_mid_epoch_resume_yields_exactly_the_rest():
    s = ResumableSampler(11, seed=5, rank=1, world_size=2)
    s.set_epoch(4)
    full = list(s)
    it = iter(s)
    first = [next(it) for _ in range(4)]
    state = s.state_dict()
    assert state["epoch"] == 4 and state["offset"] == 4
    fresh = ResumableSampler(11, seed=5, rank=1, world_size=2)
    fresh.load_state_dict(state)
    assert len(fresh) == len(full) - 4
    rest = list(fresh)
    assert first + rest == full
    assert list(fresh) == full  # the next pass of the same epoch is complete again


def test_explicit_consumed_and_finished_epoch_rolls_over():
    s = ResumableSampler(6, seed=0, rank=0, world_size=1)
    list(s)
    state = s.state_dict(consumed=6)
    t = ResumableSampler(6, seed=0, rank=0, world_size=1)
    t.load_state_dict(state)
    assert t.epoch == 1 and t.start == 0
    t.load_state_dict(s.state_dict(consumed=2))
    assert list(t) == s.epoch_indices(0).tolist()[2:]


def test_resume_refuses_other_world_size_or_seed():
    state = ResumableSampler(6, seed=0, rank=0, world_size=2).state_dict(consumed=1)
    with pytest.raises(ValueError, match="world size"):
        ResumableSampler(6, seed=0, rank=0, world_size=1).load_state_dict(state)
    with pytest.raises(ValueError, match="seed"):
        ResumableSampler(6, seed=1, rank=0, world_size=2).load_state_dict(state)


def test_split_episodes_fraction_and_count():
    train, val = split_episodes(10, 0.2, seed=0)
    assert len(val) == 2 and len(train) == 8
    assert sorted(train + val) == list(range(10)) and not set(train) & set(val)
    assert split_episodes(10, 0.2, seed=0) == (train, val)
    assert split_episodes(10, 0.2, seed=1) != (train, val)
    assert len(split_episodes(10, 3, seed=0)[1]) == 3
    assert split_episodes(3, 0.1)[1] != []  # a positive fraction holds out at least one
    assert split_episodes(1, 0.5) == ([0], [])
    assert split_episodes(4, 0) == ([0, 1, 2, 3], [])


@pytest.mark.parametrize("val", [5, 7, 2.5, -0.1])
def test_split_episodes_bad_values(val):
    with pytest.raises(ConfigError):
        split_episodes(5, val)
