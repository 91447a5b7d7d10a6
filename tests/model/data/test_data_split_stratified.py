"""The take-level split stratified by group (content/style), and `split_data`'s choice of split."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.clips import split, split_data, split_stratified
from model.data.dataset import PreparedData
from model.skeleton import CMU21

CONTENTS = ("walk", "walk-turn-left", "walk-turn-right", "run")
STYLES = ("active", "elderly", "exhausted", "feminine", "masculine", "normal", "youthful")
FRACTIONS = (0.8, 0.1, 0.1)


def labelled_takes(seed: int = 1, takes=(15, 57), clips=(1, 7)):
    """Per-clip (segment, group, content, style) of 28 groups of 15..57 takes of 1..7 clips each,
    like the Bandai set at 3 s clips; segments numbered in file order, groups interleaved."""
    rng = np.random.default_rng(seed)
    segment, content, style = [], [], []
    seg = 0
    for c in CONTENTS:
        for s in STYLES:
            for _ in range(rng.integers(*takes, endpoint=True)):
                n = int(rng.integers(*clips, endpoint=True))
                segment += [seg] * n
                content += [c] * n
                style += [s] * n
                seg += 1
    content, style = np.array(content), np.array(style)
    group = np.char.add(np.char.add(content, "/"), style)
    return np.array(segment), group, content, style


def test_parts_are_take_disjoint_and_cover_every_clip():
    segment, group, _, _ = labelled_takes()
    parts = split_stratified(segment, group, FRACTIONS, seed=0)
    everything = np.concatenate(parts)
    assert sorted(everything.tolist()) == list(range(len(segment)))  # each clip exactly once
    segs = [set(segment[p].tolist()) for p in parts]
    assert not (segs[0] & segs[1] or segs[0] & segs[2] or segs[1] & segs[2])
    assert all((np.diff(p) > 0).all() for p in parts)  # sorted index arrays


def test_every_group_is_in_every_part_near_its_fraction():
    segment, group, _, _ = labelled_takes()
    parts = split_stratified(segment, group, FRACTIONS, seed=0)
    for g in np.unique(group):
        in_group = group == g
        total = in_group.sum()
        largest = np.bincount(segment[in_group]).max()  # a part can miss its share by under one take
        for p, f in zip(parts, FRACTIONS):
            got = in_group[p].sum()
            assert got > 0, (g, f)
            assert abs(got - f * total) <= largest, (g, f, got, f * total)
    overall = [len(p) / len(segment) for p in parts]
    np.testing.assert_allclose(overall, FRACTIONS, atol=0.02)


def test_split_is_deterministic_and_the_seed_matters():
    segment, group, _, _ = labelled_takes()
    a = split_stratified(segment, group, FRACTIONS, seed=3)
    b = split_stratified(segment, group, FRACTIONS, seed=3)
    c = split_stratified(segment, group, FRACTIONS, seed=4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_a_groups_split_does_not_depend_on_the_other_groups():
    segment, group, _, _ = labelled_takes()
    keep = ~np.char.startswith(group, "run/")
    full = split_stratified(segment, group, FRACTIONS, seed=0)
    part = split_stratified(segment[keep], group[keep], FRACTIONS, seed=0)
    kept = np.flatnonzero(keep)
    for f, p in zip(full, part):
        assert set(segment[np.intersect1d(f, kept)].tolist()) == set(segment[kept[p]].tolist())


def test_small_groups():
    # one segment: training only; three single-clip segments: one in each part
    segment = np.array([0, 0, 1, 2, 3])
    group = np.array(["a", "a", "b", "b", "b"])
    tr, va, te = split_stratified(segment, group, FRACTIONS, seed=0)
    assert set(segment[tr]) >= {0} and len(va) == 1 and len(te) == 1
    assert set(segment[va].tolist()) | set(segment[te].tolist()) <= {1, 2, 3}


def test_a_segment_with_two_groups_is_an_error():
    with pytest.raises(ValueError, match="segment 1 has clips of groups"):
        split_stratified(np.array([0, 1, 1]), np.array(["a", "a", "b"]))
    with pytest.raises(ValueError, match="fractions"):
        split_stratified(np.array([0]), np.array(["a"]), (0.5, 0.5, 0.5))


def prepared(segment, content=None, style=None) -> PreparedData:
    n = len(segment)
    return PreparedData(np.zeros((n, 2, CMU21.pose_dim + 3), np.float32), CMU21, 20.0, np.array(["x.bvh"] * n),
                        np.asarray(segment), np.zeros(n, int), style=style, content=content)


def test_split_data_stratifies_labelled_data_and_keeps_split_otherwise():
    segment, _, content, style = labelled_takes(seed=2)
    groups = np.array([f"{c}/{s}" for c, s in zip(content, style)])  # built here, not by the code under test
    labelled = split_data(prepared(segment, content, style), FRACTIONS, seed=5)
    for x, y in zip(labelled, split_stratified(segment, groups, FRACTIONS, seed=5)):
        np.testing.assert_array_equal(x, y)
    plain = split_data(prepared(segment), FRACTIONS, seed=5)
    for x, y in zip(plain, split(segment, FRACTIONS, seed=5)):
        np.testing.assert_array_equal(x, y)
