"""Ordered image sequences: detecting them, and the image pairs to match in them.

A video or a walk-through is matched along the sequence (each frame with the next ``window`` frames and
with frames 2^k apart beyond that) plus loop-closure pairs: for each frame, the frames whose SIFT
descriptors look most alike by a bag of visual words built from the features already extracted
(k-means vocabulary on a sample of the set's descriptors, tf-idf weights, cosine similarity). Nothing is
downloaded: COLMAP's own loop detection needs a pretrained vocabulary tree, which this tool does not ship.

A folder is taken as a sequence when its names form a numeric run (one common prefix and suffix around
an increasing frame number with a constant step) or, failing that, when consecutive images are far more
alike than distant ones (median similarity of neighbours over the median of pairs more than
``window`` apart above SEQUENCE_RATIO).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

VOCABULARY_SIZE = 256
SAMPLE_PER_IMAGE = 400
KMEANS_ITERATIONS = 12
SEQUENCE_RATIO = 2.0  # auto: neighbours at least this much more alike than distant frames
_NUMBER = re.compile(r"^(.*?)(\d+)(\D*)$")


@dataclass
class SequenceDecision:
    sequential: bool
    reason: str


def numeric_run(names: list[str]) -> bool:
    """True when the names are prefix + number + suffix with one prefix/suffix and a constant step."""
    if len(names) < 3:
        return False
    parts = [_NUMBER.match(n) for n in names]
    if any(p is None for p in parts):
        return False
    if len({(p.group(1), p.group(3)) for p in parts}) != 1:
        return False
    numbers = np.array(sorted(int(p.group(2)) for p in parts))
    steps = np.diff(numbers)
    return bool(steps.min() > 0 and (steps == steps[0]).all())


def describe_names(names: list[str]) -> str:
    return f"{names[0]} … {names[-1]}" if len(names) > 1 else names[0]


def _kmeans(samples: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Lloyd's k-means with a fixed initialisation (deterministic for a given seed)."""
    rng = np.random.default_rng(seed)
    k = min(k, len(samples))
    centres = samples[rng.choice(len(samples), size=k, replace=False)].copy()
    for _ in range(KMEANS_ITERATIONS):
        labels = _assign(samples, centres)
        sums = np.zeros_like(centres)
        np.add.at(sums, labels, samples)
        counts = np.bincount(labels, minlength=k)
        filled = counts > 0
        centres[filled] = sums[filled] / counts[filled, None]
    return centres


def _assign(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    # argmin |d - c|^2 = argmax (d.c - |c|^2 / 2), in blocks to bound memory
    half_norm = 0.5 * np.einsum("ij,ij->i", centres, centres)
    labels = np.empty(len(descriptors), dtype=np.int64)
    for start in range(0, len(descriptors), 65536):
        block = descriptors[start : start + 65536]
        labels[start : start + 65536] = np.argmax(block @ centres.T - half_norm, axis=1)
    return labels


def similarity_matrix(descriptors: list[np.ndarray], seed: int = 0) -> np.ndarray:
    """[N, N] cosine similarity of tf-idf bag-of-words vectors (diagonal 1; empty images 0)."""
    rng = np.random.default_rng(seed)
    as_float = [np.asarray(d, dtype=np.float32) for d in descriptors]
    sample = []
    for d in as_float:
        if len(d):
            take = rng.choice(len(d), size=min(SAMPLE_PER_IMAGE, len(d)), replace=False)
            sample.append(d[np.sort(take)])
    n = len(as_float)
    if not sample:
        return np.eye(n)
    centres = _kmeans(np.concatenate(sample), VOCABULARY_SIZE, seed)
    k = len(centres)
    counts = np.zeros((n, k), dtype=np.float64)
    for i, d in enumerate(as_float):
        if len(d):
            counts[i] = np.bincount(_assign(d, centres), minlength=k)
    document_frequency = (counts > 0).sum(axis=0)
    idf = np.log(n / np.maximum(document_frequency, 1))
    vectors = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1) * idf
    norms = np.linalg.norm(vectors, axis=1, keepdims=True)
    vectors = np.divide(vectors, norms, out=np.zeros_like(vectors), where=norms > 0)
    return vectors @ vectors.T


def looks_sequential(similarity: np.ndarray, window: int) -> tuple[bool, float]:
    """(neighbours much more alike than distant frames?, the ratio of the two medians)."""
    n = len(similarity)
    if n <= window + 2:
        return False, 0.0
    neighbours = np.median(np.diag(similarity, 1))
    i, j = np.triu_indices(n, k=window + 1)
    distant = float(np.median(similarity[i, j]))
    ratio = float(neighbours / max(distant, 1e-9))
    return ratio > SEQUENCE_RATIO, ratio


def sequential_pairs(n: int, window: int, quadratic: bool = True) -> set[tuple[int, int]]:
    """Index pairs (i < j): j - i <= window, plus j - i = 2^k beyond the window when ``quadratic``."""
    pairs = set()
    for i in range(n):
        for d in range(1, window + 1):
            if i + d < n:
                pairs.add((i, i + d))
        if quadratic:
            d = 1
            while i + d < n:
                if d > window:
                    pairs.add((i, i + d))
                d *= 2
    return pairs


def loop_pairs(similarity: np.ndarray, per_image: int, min_gap: int) -> set[tuple[int, int]]:
    """For every image its ``per_image`` most similar images at least ``min_gap`` frames away."""
    n = len(similarity)
    pairs = set()
    for i in range(n):
        scores = similarity[i].copy()
        lo, hi = max(0, i - min_gap + 1), min(n, i + min_gap)
        scores[lo:hi] = -np.inf
        order = np.argsort(-scores, kind="stable")[:per_image]
        for j in order:
            if np.isfinite(scores[j]) and scores[j] > 0:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return pairs
