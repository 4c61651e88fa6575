"""calibrate's features decided once and its mapper choice (issue 35).

- The first pass's subset of the one extraction is the set a separate extraction at the first pass's cap
  gives, keypoints and descriptors, on a real frame.
- A synthetic turn in place that the incremental mapper splits into two models is one model with
  ``--mapper auto`` (the global mapper with the largest model's camera), with the true camera centres.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import need_shared


def _extract(database, folder, name, cap):
    import pycolmap

    options = pycolmap.FeatureExtractionOptions()
    options.sift.max_num_features = cap
    options.max_image_size = 1600
    options.num_threads = 1
    pycolmap.extract_features(database, folder, image_names=[name], extraction_options=options,
                              device=pycolmap.Device.cpu)


def _features(database):
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        (image,) = db.read_all_images()
        return np.asarray(db.read_keypoints(image.image_id)), np.asarray(db.read_descriptors(image.image_id).data)
    finally:
        db.close()


def test_first_pass_subset_is_what_an_extraction_at_its_cap_gives(tmp_path):
    import pycolmap

    from pipelines.scene import sfm

    folder = need_shared("pool-turn", "images")
    name = sorted(p.name for p in folder.iterdir())[0]  # a 1280x720 frame of the pool floor: 5.4 k features
    _extract(tmp_path / "wide.db", folder, name, sfm.SECOND_PASS_FEATURES)
    _extract(tmp_path / "capped.db", folder, name, 2048)
    wide_k, wide_d = _features(tmp_path / "wide.db")
    capped_k, capped_d = _features(tmp_path / "capped.db")
    assert len(capped_k) < len(wide_k)  # the cap did bite: the subset is a real choice
    rows = sfm.first_pass_rows(wide_k, 2048, 720, coarse_first=False)
    np.testing.assert_array_equal(wide_k[rows], capped_k)
    np.testing.assert_array_equal(wide_d[rows], capped_d)

    # write_first_pass copies that subset into a database with the same image rows.
    opts = sfm.SfmOptions(images=folder)
    sfm.insert_in_order(opts, [name], folder, tmp_path / "first.db")
    left_out = sfm.write_first_pass(tmp_path / "wide.db", tmp_path / "first.db", [name], 2048, coarse_first=False)
    first_k, first_d = _features(tmp_path / "first.db")
    np.testing.assert_array_equal(first_k, capped_k)
    np.testing.assert_array_equal(first_d, capped_d)
    assert left_out == {name: len(wide_k) - len(capped_k)}
    assert pycolmap.FeatureExtractionOptions().sift.max_num_features == sfm.SECOND_PASS_FEATURES


def test_first_pass_rows_counts_features_not_orientations():
    from pipelines.scene.sfm import first_pass_rows

    # Three scale levels written finest first, each in raster order (y from top to bottom); the second
    # orientation of a feature is a second row at the same place.
    def level(n, seed):
        y = np.sort(np.random.default_rng(seed).uniform(0, 100, n))
        return np.stack([np.full(n, 5.0), y], axis=1)

    fine, middle, coarse = level(50, 0), level(30, 1), level(20, 2)
    middle = np.repeat(middle, 2, axis=0)  # every middle feature has two orientations: 60 rows, 30 features
    rows = np.concatenate([fine, middle, coarse])
    # Levels are kept from the coarsest down until their count first exceeds the cap, that level included.
    assert first_pass_rows(rows, 19, 100, coarse_first=False) == slice(110, 130)  # 20 > 19: the coarsest alone
    assert first_pass_rows(rows, 20, 100, coarse_first=False) == slice(50, 130)  # 20 is not > 20: and the next
    assert first_pass_rows(rows, 49, 100, coarse_first=False) == slice(50, 130)
    assert first_pass_rows(rows, 50, 100, coarse_first=False) == slice(0, 130)
    assert first_pass_rows(rows, 1000, 100, coarse_first=False) == slice(0, 130)
    # Coarsest first (the covariant detector's order): the first N features, every orientation of the last.
    assert first_pass_rows(middle, 3, 100, coarse_first=True) == slice(0, 6)


# ------------------------------------------------------------------------------ a turn in place


def _turn_poses(drive=6, turn=8, step=0.25, degrees=90.0):
    """Camera centres and world-to-camera rotations: a drive along +z, a turn in place about the vertical
    by ``degrees``, a drive along the new heading."""
    def yaw(angle):
        c, s = np.cos(angle), np.sin(angle)
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # world from camera

    rotations, centres = [], []
    for i in range(drive):
        rotations.append(np.eye(3))
        centres.append(np.array([0.0, 0.0, i * step]))
    pivot = centres[-1]
    for j in range(1, turn + 1):
        rotations.append(yaw(np.deg2rad(degrees * j / turn)).T)
        centres.append(pivot)
    heading = yaw(np.deg2rad(degrees))
    for i in range(1, drive + 1):
        rotations.append(heading.T)
        centres.append(pivot + heading @ np.array([0.0, 0.0, i * step]))
    return rotations, centres


def _turn_database(path, seed=0, points=3000, focal=500.0, size=(640, 480)):
    """Keypoints and descriptors of random points on the walls and floor of a room seen along the turn
    (a descriptor per point plus noise per view, half a pixel of noise on the positions): a COLMAP
    database for matching and mapping, no images."""
    import pycolmap

    rng = np.random.default_rng(seed)
    width, height = size
    half = 6.0
    u, v = rng.uniform(-half, half, points), rng.uniform(-1.5, 1.5, points)
    wall = rng.integers(0, 5, points)
    X = np.stack([np.select([wall == 2, wall == 3], [half, -half], u),
                  np.where(wall == 4, 1.5, v),
                  np.select([wall == 0, wall == 1, wall == 4], [half + 1.5, -half, rng.uniform(-half, half + 1.5, points)],
                            u + 1.5)], axis=1)
    descriptors = rng.integers(0, 256, size=(points, 128)).astype(np.float64)
    db = pycolmap.Database.open(str(path))
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=width, height=height,
                             params=[focal * 1.2, width / 2, height / 2, 0.0])  # the focal to be found
    camera_id = db.write_camera(camera)
    rotations, centres = _turn_poses()
    truth = {}
    for k, (R, C) in enumerate(zip(rotations, centres)):
        local = (R @ (X - C).T).T
        uv = focal * local[:, :2] / np.maximum(local[:, 2:3], 1e-9) + [width / 2, height / 2]
        seen = np.flatnonzero((local[:, 2] > 0.3) & (uv[:, 0] > 1) & (uv[:, 0] < width - 1) & (uv[:, 1] > 1)
                              & (uv[:, 1] < height - 1))
        name = f"frame_{k:03d}.png"
        image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
        keypoints = np.zeros((len(seen), 4), dtype=np.float32)
        keypoints[:, :2] = uv[seen] + rng.normal(0.0, 0.5, (len(seen), 2))
        keypoints[:, 2] = 2.0
        db.write_keypoints(image_id, keypoints)
        features = pycolmap.FeatureDescriptors()
        features.data = np.clip(descriptors[seen] + rng.normal(0.0, 6.0, (len(seen), 128)), 0, 255).astype(np.uint8)
        features.type = pycolmap.FeatureExtractorType.SIFT
        db.write_descriptors(image_id, features)
        truth[name] = C
    db.close()
    return truth


@pytest.fixture(scope="module")
def turn(tmp_path_factory):
    import pycolmap

    from pipelines.scene import sfm

    root = tmp_path_factory.mktemp("turn")
    truth = _turn_database(root / "database.db")
    names = sorted(truth)
    opts = sfm.SfmOptions(images=root / "images")
    (root / "images").mkdir()
    pairs = sfm.image_pairs({"used": "exhaustive"}, names, None)
    sfm.match(root / "database.db", names, pairs, sfm.match_options(opts, pycolmap.Device.cpu, guided=False),
              pycolmap.Device.cpu, root, "match", sfm.verification_options(opts), 0)
    return root, opts, truth


def test_incremental_mapper_splits_the_turn_and_auto_keeps_it_one_model(turn):
    import pycolmap

    from pipelines.scene import colmap as colmap_io
    from pipelines.scene.mapper import AGREEMENT, choose_model, global_map
    from pipelines.scene.sfm import largest

    root, opts, truth = turn
    models, best, record = choose_model(opts, "auto", root / "database.db", root / "auto", len(truth),
                                        pycolmap.Device.cpu)
    # The incremental mapper first (its models come back): nothing to triangulate through the turn, so the
    # views after it start a second model ...
    assert len(models) >= 2 and max(m.num_reg_images() for m in models.values()) < len(truth)
    assert record["used"] == "global" and best.num_reg_images() == len(truth)  # ... then one model
    assert record["reason"].startswith(f"incremental split {sorted((m.num_reg_images() for m in models.values()), reverse=True)}")
    assert record["global"]["agreement_rms"] <= AGREEMENT and "registered 20 in one model" in record["reason"]
    # and it agrees with the smaller incremental model as well, on the views that one has
    others = record["global"]["agreement_other_models"]
    assert others and all(o["agreement_rms"] <= AGREEMENT and o["common_images"] >= 3 for o in others), others
    # The centres are the true ones to a few per cent of the 2.5 m path (measured: 4.8 cm RMS, 9.7 cm at
    # worst; one model of the wrong shape would be off by metres), the focal the incremental model found.
    err = colmap_io.centre_alignment_errors(colmap_io.camera_centers(best), truth, 1.0)
    assert np.sqrt(np.mean(err**2)) < 0.07 and err.max() < 0.14, err
    assert abs(best.cameras[1].params[0] - 500.0) < 5.0
    # The global mapper on one thread with the seed set is reproducible to the bit, as the incremental one.
    again = largest(global_map(opts, root / "database.db", root / "again", pycolmap.Device.cpu,
                               camera_from=largest(models)))
    first, second = colmap_io.camera_centers(best), colmap_io.camera_centers(again)
    assert first.keys() == second.keys() and all(np.array_equal(first[n], second[n]) for n in first)
