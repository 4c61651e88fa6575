"""Sequence detection, sequential and loop-closure pairs, enhancement decisions (pure functions)."""

from __future__ import annotations

import numpy as np
import pytest

from pipelines.scene import enhance, sequence


@pytest.mark.parametrize("names, expected", [
    ([f"frame_{i:05d}.jpg" for i in range(30)], True),
    ([f"IMG_{i}.JPG" for i in range(100, 160, 2)], True),       # a constant step of 2
    (["a.jpg", "b.jpg", "c.jpg", "d.jpg"], False),               # no numbers
    ([f"{i:04d}.png" for i in (0, 1, 2, 7, 8)], False),          # a gap: not one run
    ([f"left_{i}.png" for i in range(5)] + [f"right_{i}.png" for i in range(5)], False),  # two prefixes
])
def test_numeric_run(names, expected):
    assert sequence.numeric_run(sorted(names)) is expected


def test_sequential_pairs_window_and_quadratic():
    pairs = sequence.sequential_pairs(40, window=3, quadratic=True)
    assert all(0 < j - i for i, j in pairs)
    assert {(5, 6), (5, 7), (5, 8)} <= pairs and (5, 10) not in pairs and (5, 11) not in pairs
    assert {(0, 4), (0, 8), (0, 16), (0, 32)} <= pairs   # powers of two beyond the window
    assert len(sequence.sequential_pairs(40, window=3, quadratic=False)) == 3 * 40 - 6


def test_loop_pairs_pick_the_most_similar_frames_outside_the_window():
    n = 30
    sim = np.eye(n) + 0.01
    sim[2, 25] = sim[25, 2] = 0.9   # a loop: frame 25 revisits frame 2
    pairs = sequence.loop_pairs(sim, per_image=1, min_gap=5)
    assert (2, 25) in pairs
    assert all(j - i >= 5 for i, j in pairs)


def test_bag_of_words_similarity_finds_revisits_and_sequence_order():
    rng = np.random.default_rng(0)
    # 24 "frames" whose descriptors drift along a path of places; frame 20 revisits place 3.
    places = rng.normal(size=(30, 128)).astype(np.float32) * 5
    frames = []
    for i in range(24):
        place = 3 if i == 20 else i
        base = np.concatenate([places[max(place - 1, 0)], places[place], places[min(place + 1, 29)]]).reshape(3, 128)
        frames.append(np.repeat(base, 60, axis=0) + rng.normal(size=(180, 128)).astype(np.float32))
    sim = sequence.similarity_matrix(frames, seed=0)
    assert sim.shape == (24, 24) and np.allclose(np.diag(sim), 1.0)
    assert np.argmax(np.where(np.abs(np.arange(24) - 20) > 3, sim[20], -1)) == 3
    ordered, ratio = sequence.looks_sequential(sim, window=3)
    assert ordered and ratio > sequence.SEQUENCE_RATIO
    shuffled = rng.permutation(24)
    ordered, ratio = sequence.looks_sequential(sim[np.ix_(shuffled, shuffled)], window=3)
    assert not ordered


def test_enhance_plan_decides_from_cast_and_contrast():
    rng = np.random.default_rng(1)
    neutral = rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8)          # grey, full contrast
    murky = np.stack([rng.integers(10, 20, (60, 80)), rng.integers(50, 70, (60, 80)),
                      rng.integers(60, 80, (60, 80))], axis=-1).astype(np.uint8)  # blue-green, low contrast
    images = {"a.png": neutral, "b.png": murky}
    plan = enhance.plan("auto", sorted(images), images.__getitem__)
    assert plan.per_image == {"a.png": [], "b.png": ["wb", "clahe"]}
    assert plan.stats["b.png"]["cast"] > enhance.CAST_LIMIT > plan.stats["a.png"]["cast"]
    assert plan.stats["b.png"]["contrast"] < enhance.CONTRAST_LIMIT < plan.stats["a.png"]["contrast"]
    out = enhance.apply(murky, plan.per_image["b.png"], plan.wb_gains)
    assert out.dtype == np.uint8 and out.shape == murky.shape
    assert enhance.image_statistics(out)["contrast"] > 2 * plan.stats["b.png"]["contrast"]
    assert enhance.plan("none", sorted(images), images.__getitem__).changes_pixels is False
    forced = enhance.plan("clahe", sorted(images), images.__getitem__)
    assert forced.per_image == {"a.png": ["clahe"], "b.png": ["clahe"]} and forced.wb_gains is None
    dehazed = enhance.apply(murky, ["dehaze"])
    assert dehazed.shape == murky.shape and dehazed.dtype == np.uint8
