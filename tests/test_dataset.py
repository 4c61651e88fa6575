"""The dataset's photos: read lazily, a bounded cache, and checked against the model before training."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipelines.common.errors import UserError
from pipelines.io.images import read_image
from pipelines.scene.dataset import load_dataset

from .test_train import _cfg, _copy_scene, _final_params, make_workspace


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_workspace(tmp_path_factory.mktemp("lazy"), n_views=6)


def test_photos_are_read_when_asked_for_and_equal_eager_decoding(scene):
    data = load_dataset(scene / "calibrate")
    images = data.images
    assert images.stats == {"reads": 0, "hits": 0}  # nothing decoded yet
    for i, view in enumerate(data.views):
        eager = read_image(scene / "calibrate" / "images" / view.name).astype(np.float32) / 255.0
        assert np.array_equal(images[i], eager) and images[i].dtype == np.float32
    assert images.stats == {"reads": 6, "hits": 6}
    assert images.cached_bytes == 6 * 64 * 48 * 3  # 8-bit pixels, not float
    assert np.array_equal(images[-1], images[5]) and len(images[1:3]) == 2
    with pytest.raises(IndexError):
        images[6]


def test_the_cache_holds_at_most_its_budget(scene):
    one = 64 * 48 * 3
    data = load_dataset(scene / "calibrate", image_cache_mb=2.5 * one / 2**20)  # room for two photos
    images = data.images
    first = images[0].copy()
    for i in (1, 2):
        images[i]
        assert images.cached_bytes <= 2.5 * one
    assert images.cached_bytes == 2 * one
    assert np.array_equal(images[0], first)  # evicted (least recently used), decoded again, the same
    assert images.stats == {"reads": 4, "hits": 0}
    images[0]
    assert images.stats["hits"] == 1
    none = load_dataset(scene / "calibrate", image_cache_mb=0).images
    none[0], none[0]
    assert none.stats == {"reads": 2, "hits": 0} and none.cached_bytes == 0


def test_a_bad_photo_is_found_before_training(scene, tmp_path):
    import cv2

    work = _copy_scene(scene, tmp_path / "w")
    images = work / "calibrate" / "images"
    cv2.imwrite(str(images / "view_002.png"), np.zeros((20, 30, 3), np.uint8))
    with pytest.raises(UserError, match=r"view_002.png: image is 30×20 but the model says 64×48"):
        load_dataset(work / "calibrate")
    (images / "view_002.png").write_bytes(b"not a png")
    with pytest.raises(UserError, match=r"view_002.png: cannot be read as an image"):
        load_dataset(work / "calibrate")
    (images / "view_002.png").unlink()
    with pytest.raises(UserError, match=r"view_002.png: image of the COLMAP model is missing"):
        load_dataset(work / "calibrate")
    assert load_dataset(work / "calibrate", load_images=False).images == []


def test_training_without_a_cache_gives_the_same_numbers(scene, tmp_path):
    from pipelines.train import run

    cached = run(_cfg(_copy_scene(scene, tmp_path / "a"), num_threads=1))
    uncached = run(_cfg(_copy_scene(scene, tmp_path / "b"), num_threads=1, image_cache_mb=0))
    a, b = _final_params(cached), _final_params(uncached)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_device_copies_keep_to_their_budget_and_equal_the_host_conversion(scene):
    """The training loop's view of the photos: with copies kept on the device (what it does on CUDA, here on
    the CPU), the same float32 values as converting on the host, and at most the budget held."""
    from pipelines.scene.views import DeviceImages

    one = 64 * 48 * 3
    data = load_dataset(scene / "calibrate")
    plain = DeviceImages(data.images, torch.device("cpu"))
    kept = DeviceImages(data.images, torch.device("cpu"), cache_bytes=2 * one, keep_on_device=True)
    for i in (0, 1, 2, 0, 5, 5, 3):
        assert torch.equal(kept[i], plain[i]) and kept[i].dtype == torch.float32
        assert kept._held <= 2 * one and len(kept._on_device) <= 2
    assert list(kept._on_device) == [5, 3]  # the two used last
    xy = torch.tensor([[0, 0], [63, 47], [10, 5]])
    assert torch.equal(plain.pixels(4, xy), plain[4][xy[:, 1], xy[:, 0]])
