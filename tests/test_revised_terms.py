"""Issue 23's terms as SPEC §3 now gives them, against values worked out by hand: the least-squares shared
colour J* of L_HL and the pull of each view's clean render onto it, L_MV, the held-out anchors of SPEC §6
and the per-view appearance's colour map."""

from __future__ import annotations

import pytest
import torch

from pipelines.losses import anchor_depth_loss, haze_line_loss, haze_line_loss_paper, shared_clean_colour
from pipelines.model.appearance import ViewAppearance

from .conftest import need_shared

F64 = torch.float64


def _random_haze(seed: int, anchors: int = 5, views: int = 4):
    """Photos near (not on) the haze lines of one clean colour in [0.2, 0.8]³ per anchor."""
    gen = torch.Generator().manual_seed(seed)
    transmission = 0.2 + 0.8 * torch.rand(anchors, views, 3, generator=gen, dtype=F64)
    airlight = 0.5 + 0.4 * torch.rand(1, views, 3, generator=gen, dtype=F64)
    backscatter = (1 - transmission) * airlight
    colour = 0.2 + 0.6 * torch.rand(anchors, 1, 3, generator=gen, dtype=F64)
    observed = transmission * colour + backscatter + 0.03 * torch.randn(anchors, views, 3, generator=gen, dtype=F64)
    clean = torch.rand(anchors, views, 3, generator=gen, dtype=F64)
    valid = torch.ones(anchors, views, dtype=torch.bool)
    valid[0, 1] = valid[2, 0] = valid[2, 3] = False
    return observed, clean, transmission, backscatter, valid, airlight


# --------------------------------------------------------------------------------------------------- J*


def _lbfgs_minimiser(residual) -> torch.Tensor:  # [3]
    """The J minimising Σ ‖residual(J)‖² by L-BFGS from J = 0.5 (asserted inside the unit cube, where the
    closed form needs no clip)."""
    J = torch.full((3,), 0.5, dtype=F64, requires_grad=True)
    opt = torch.optim.LBFGS([J], lr=1.0, max_iter=200, tolerance_grad=1e-14, tolerance_change=1e-16)

    def objective():
        opt.zero_grad()
        r = residual(J)
        value = (r * r).sum()
        value.backward()
        return value

    opt.step(objective)
    found = J.detach()
    assert bool(((found > 0) & (found < 1)).all()), "pick values whose minimiser is in [0, 1]"
    return found


def test_shared_colour_is_the_least_squares_point_of_the_haze_lines():
    """J* in closed form equals a numerical minimiser of Σ_v ‖I_v − A_v − α_v (J − A_v)‖² (SPEC §3)."""
    observed, _, alpha, backscatter, valid, airlight = _random_haze(0)
    shared = shared_clean_colour(observed, alpha, backscatter, valid)
    for a in range(valid.shape[0]):
        views = valid[a].nonzero().flatten()
        A = airlight[0, views]
        unclipped = _lbfgs_minimiser(lambda J: observed[a, views] - A - alpha[a, views] * (J - A))
        torch.testing.assert_close(shared[a], unclipped, rtol=0, atol=1e-7)
    assert not shared.requires_grad


def test_shared_colour_is_the_least_squares_point_under_water_with_two_extinctions():
    """Water (SeaThru): I_v = J e^{−β_D d_v} + B∞ (1 − e^{−β_B d_v}) with β_B ≠ β_D per channel, so a
    view's observations do not lie on one line toward one airlight. J* (given τ_D as the transmission and
    the back-scatter as S) still equals a numerical minimiser of Σ_v ‖I_v − S_v − τ_D,v J‖²: the form is
    linear in J whatever the two rates, so SPEC §3's J* needs no water form."""
    gen = torch.Generator().manual_seed(5)
    anchors, views = 6, 5
    beta_d, beta_b = torch.tensor([0.5, 0.2, 0.15], dtype=F64), torch.tensor([0.3, 0.35, 0.25], dtype=F64)
    veil = torch.tensor([0.05, 0.3, 0.4], dtype=F64)
    distance = 0.5 + 4 * torch.rand(anchors, views, 1, generator=gen, dtype=F64)
    t_d, t_b = torch.exp(-beta_d * distance), torch.exp(-beta_b * distance)
    backscatter = veil * (1 - t_b)
    colour = 0.2 + 0.6 * torch.rand(anchors, 1, 3, generator=gen, dtype=F64)
    observed = t_d * colour + backscatter + 0.02 * torch.randn(anchors, views, 3, generator=gen, dtype=F64)
    valid = torch.ones(anchors, views, dtype=torch.bool)
    valid[1, 0] = valid[4, 2] = False
    shared = shared_clean_colour(observed, t_d, backscatter, valid)
    for a in range(anchors):
        seen = valid[a].nonzero().flatten()
        unclipped = _lbfgs_minimiser(lambda J: observed[a, seen] - backscatter[a, seen] - t_d[a, seen] * J)
        torch.testing.assert_close(shared[a], unclipped, rtol=0, atol=1e-7)


def test_shared_colour_is_clipped_to_the_unit_cube_where_the_minimiser_lies_outside():
    # one channel's minimiser at 2.0 and one at −0.5: each channel is its own parabola, so the clip is the
    # constrained minimiser
    alpha = torch.full((1, 2, 3), 0.5, dtype=F64)
    backscatter = torch.zeros(1, 2, 3, dtype=F64)
    observed = torch.tensor([[[1.0, -0.25, 0.2], [1.0, -0.25, 0.2]]], dtype=F64)
    shared = shared_clean_colour(observed, alpha, backscatter, torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(shared, torch.tensor([[1.0, 0.0, 0.4]], dtype=F64))


def test_revised_haze_lines_hand_computed():
    # one anchor, two views, grey channels: α = (.5, .8), S = (.1, .2), I = (.4, .6)
    # J* = (.5·.3 + .8·.4) / (.25 + .64) = .47 / .89
    alpha = torch.tensor([[[0.5] * 3, [0.8] * 3]], dtype=F64)
    backscatter = torch.tensor([[[0.1] * 3, [0.2] * 3]], dtype=F64)
    observed = torch.tensor([[[0.4] * 3, [0.6] * 3]], dtype=F64)
    clean = torch.tensor([[[0.5] * 3, [0.6] * 3]], dtype=F64)
    valid = torch.ones(1, 2, dtype=torch.bool)
    j = 0.47 / 0.89
    line = (0.3 - 0.5 * j) ** 2 + (0.4 - 0.8 * j) ** 2
    pull = 0.25 * (0.5 - j) ** 2 + 0.64 * (0.6 - j) ** 2
    expected = 3 * (line + pull) / 2
    assert float(haze_line_loss(observed, clean, alpha, backscatter, valid)) == pytest.approx(expected, rel=1e-12)
    # an anchor seen in one view only is no constraint, and does not dilute the mean
    valid2 = torch.tensor([[True, True], [True, False]])
    double = lambda t: torch.cat([t, t])
    got = haze_line_loss(double(observed), double(clean), double(alpha), double(backscatter), valid2)
    assert float(got) == pytest.approx(expected, rel=1e-12)


def test_second_part_pulls_the_clean_renders_onto_j_star_and_vanishes_there():
    observed, clean, alpha, backscatter, valid, _ = _random_haze(1)
    clean = clean.clone().requires_grad_(True)
    loss = haze_line_loss(observed, clean, alpha, backscatter, valid)
    loss.backward()
    grad = clean.grad
    assert float(grad[valid].abs().min()) > 0  # every valid view's clean colour is pulled
    assert float(grad[~valid].abs().max()) == 0.0
    # the gradient is 2 α² (Ĵ − J*) / (|V| · anchors): toward J*
    shared = shared_clean_colour(observed, alpha, backscatter, valid)[:, None]
    counts = valid.sum(1).to(F64)[:, None, None]
    expected = 2 * alpha**2 * (clean.detach() - shared) / counts / valid.shape[0] * valid[..., None]
    torch.testing.assert_close(grad, expected, rtol=1e-10, atol=1e-14)
    # at Ĵ_v = J* for every view the clean renders get no gradient (the first part never gives them one)
    at_shared = shared.expand_as(clean).clone().requires_grad_(True)
    haze_line_loss(observed, at_shared, alpha, backscatter, valid).backward()
    assert float(at_shared.grad.abs().max()) == 0.0


def test_paper_form_moves_the_clean_colours_only_by_their_mean():
    """The reason for the revision (SPEC §3): on photos that the renders fit, the paper form's gradient
    on the clean colours nearly cancels, the revised form's does not."""
    observed, clean, alpha, backscatter, valid, _ = _random_haze(2)
    # renders that fit each photo exactly: Ĵ_v = (I_v − S_v) / α_v, different in every view
    fitted = ((observed - backscatter) / alpha).clone().requires_grad_(True)
    haze_line_loss_paper(observed, fitted, alpha, backscatter, valid).backward()
    paper = fitted.grad.clone()
    fitted.grad = None
    haze_line_loss(observed, fitted, alpha, backscatter, valid).backward()
    revised = fitted.grad
    # the paper form: every view of an anchor gets the same gradient (through the mean) ...
    for a in range(valid.shape[0]):
        views = valid[a].nonzero().flatten()
        torch.testing.assert_close(paper[a, views], paper[a, views[:1]].expand(len(views), 3))
    # ... the revised one pulls each view toward J* by its own distance
    spread = lambda g: float(torch.stack([g[a, valid[a]].std(0).sum() for a in range(valid.shape[0])]).sum())
    assert spread(revised) > 10 * spread(paper)


# -------------------------------------------------------------------------------------------------- L_MV


def test_anchor_depth_loss_hand_computed():
    depth = torch.zeros(4, 5, 1, dtype=F64)
    depth[0, 0] = 1.9  # anchor at z = 2 in front by 5 % ... exactly at δ
    depth[1, 2] = 2.1  # behind by 5 %: also at δ
    depth[2, 3] = 1.0  # in front by 50 %: linear part
    depth[3, 4] = 4.4  # behind by 10 %
    depth = depth.requires_grad_(True)
    pixels = torch.tensor([[0.5, 0.5], [2.9, 1.1], [3.0, 2.99], [4.5, 3.5],
                           [5.0, 1.0],  # outside the image (x = W)
                           [-0.1, 1.0],  # outside the image
                           [1.5, 1.5]], dtype=F64)  # a pixel that renders no surface (D = 0)
    z = torch.tensor([2.0, 2.0, 2.0, 4.0, 3.0, 3.0, 3.0], dtype=F64)
    loss = anchor_depth_loss(depth, pixels, z, delta=0.05)
    quad = 0.5 * 0.05**2  # |r| = δ: both branches agree
    linear = 0.05 * (0.5 - 0.025)
    behind = 0.05 * (0.1 - 0.025)
    assert float(loss.detach()) == pytest.approx((quad + quad + linear + behind) / 4, rel=1e-9)
    loss.backward()
    touched = (depth.grad[..., 0] != 0).nonzero().tolist()
    assert sorted(touched) == [[0, 0], [1, 2], [2, 3], [3, 4]]
    # the sign: an anchor rendered in front of its depth is pushed back, one behind pulled forward
    assert float(depth.grad[0, 0, 0]) < 0 < float(depth.grad[1, 2, 0])
    # a small error is quadratic: r = 0.01 gives r² / 2
    small = torch.full((1, 1), 1.01, dtype=F64)
    assert float(anchor_depth_loss(small, torch.tensor([[0.5, 0.5]], dtype=F64), torch.ones(1, dtype=F64))) \
        == pytest.approx(0.5 * 0.01**2, rel=1e-9)


def test_anchor_depth_loss_gradient_reaches_the_depth_only_and_no_anchor_is_a_connected_zero():
    depth = (1 + torch.rand(6, 7, dtype=F64)).requires_grad_(True)
    pixels = (torch.rand(5, 2, dtype=F64) * torch.tensor([7.0, 6.0], dtype=F64)).requires_grad_(True)
    z = (1 + torch.rand(5, dtype=F64)).requires_grad_(True)
    anchor_depth_loss(depth, pixels, z).backward()
    assert float(depth.grad.abs().sum()) > 0
    assert pixels.grad is None and z.grad is None  # the anchors are constants
    outside = torch.tensor([[10.0, 10.0]], dtype=F64)
    none = anchor_depth_loss(depth, outside, torch.ones(1, dtype=F64))
    assert float(none.detach()) == 0.0 and none.requires_grad
    with pytest.raises(ValueError):
        anchor_depth_loss(depth, pixels.detach(), torch.ones(4, dtype=F64))


# ------------------------------------------------------------------------------------ held-out anchors


def _beer_tracks():
    """The track table of beer's real COLMAP model (71 photos; its cameras are not undistorted, so not a
    Dataset a model could train on)."""
    from pipelines.scene import colmap as colmap_io
    from pipelines.scene.dataset import Dataset, find_model_dir, read_tracks

    root = need_shared("beer")
    rec = colmap_io.read_model(find_model_dir(root))
    index = {image_id: k for k, image_id in enumerate(sorted(rec.images))}
    return Dataset(root=root, views=[], images=[], tracks=read_tracks(rec, index))


def test_held_out_anchors_are_every_fifth_track_and_disjoint_from_the_training_anchors():
    dataset = _beer_tracks()
    tracks = dataset.tracks
    assert len(tracks) > 1000
    ids = [t.id for t in tracks]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)  # real point ids, in their order
    held, train = set(dataset.anchors("held_out")), set(dataset.anchors("train"))
    assert not held & train and held | train == set(range(len(tracks)))
    assert sorted(held) == list(range(0, len(tracks), 5))  # every 5th by point id, from the first
    assert abs(len(held) / len(tracks) - 0.2) < 0.01


# ------------------------------------------------------------------------------------------- appearance


def test_view_appearance_maps_the_rendered_photo_of_its_view_only_and_the_maps_average_to_the_identity():
    appearance = ViewAppearance([2, 5])
    rgb = torch.rand(4, 6, 3)
    for view in (2, 5, 7):
        torch.testing.assert_close(appearance.apply(rgb, view), rgb)  # identity at the start
    with torch.no_grad():  # raw deviations: view 5's map is I + (P_5 − mean P) = I + (P_5 − P_2) / 2
        appearance.deviation[1, :, :3] = 2 * torch.diag(torch.tensor([0.2, -0.1, 0.1]))
        appearance.deviation[1, :, 3] = 2 * torch.tensor([0.01, 0.0, -0.02])
    out = appearance.apply(rgb, 5)
    torch.testing.assert_close(out, rgb * torch.tensor([1.2, 0.9, 1.1]) + torch.tensor([0.01, 0.0, -0.02]))
    torch.testing.assert_close(appearance.apply(rgb, 2), rgb * torch.tensor([0.8, 1.1, 0.9])
                               + torch.tensor([-0.01, 0.0, 0.02]))  # the other view: the mirror image
    torch.testing.assert_close(appearance.apply(rgb, 7), rgb)  # a test view: the identity
    maps = appearance.matrices()
    mean = (torch.tensor(maps[2][0]) + torch.tensor(maps[5][0])) / 2
    torch.testing.assert_close(mean, torch.eye(3))
    expected = 0.2**2 + 0.1**2 + 0.1**2 + 0.01**2 + 0.02**2
    assert float(appearance.pull(5).detach()) == pytest.approx(expected, rel=1e-5)
    assert float(appearance.pull(2).detach()) == pytest.approx(expected, rel=1e-5) and appearance.pull(7) is None
    state = appearance.state_dict()
    other = ViewAppearance([2, 5])
    other.load_state_dict(state)
    torch.testing.assert_close(other.apply(rgb, 5), out)
    with pytest.raises(ValueError, match="training views"):
        ViewAppearance([2, 6]).load_state_dict(state)


def test_appearance_affine_recovers_per_view_gains_and_leaves_the_clean_render_alone(tmp_path):
    """On a small synth scene whose photos have per-view RGB gains (--exposure-jitter 0.1, no clipping):
    the learned maps give each view's gain to within 5 % (after the common factor, which the centred maps
    leave to the scene). And the clean render does not depend on the maps at all: a gain put on one
    view's map changes its photo, not Ĵ."""
    import json

    import numpy as np

    from pipelines.calibrate import CalibrateConfig
    from pipelines.calibrate import run as calibrate
    from pipelines.io.images import read_image
    from pipelines.model.splat import SplatOptions
    from pipelines.model.strategy import DensifyConfig
    from pipelines.scene.dataset import load_dataset
    from pipelines.scene.views import camera_from_view
    from pipelines.seed import SeedConfig
    from pipelines.seed import run as seed
    from pipelines.synthesize import SynthConfig
    from pipelines.synthesize import run as synth
    from pipelines.train import TrainConfig
    from pipelines.train import run as train

    from .test_hybrid import _final
    from .test_train import BACKEND

    scene = synth(SynthConfig(out=tmp_path / "scene", preset="clear", views=10, size=(64, 48), num_points=300,
                              gt="test", exposure_jitter=0.1, sky=(0.35, 0.4, 0.45)))
    work = tmp_path / "work"
    calibrate(CalibrateConfig(images=scene / "images", work=work, colmap=scene / "sparse" / "0"))
    seed(SeedConfig(work=work))
    # no density control: 500 steps of the seed's Gaussians, so that what the photos' gains move is colour
    run_dir = train(TrainConfig(work=work, model="3dgs", run_name="affine", max_steps=500, eval_every=0,
                                log_every=100, checkpoint_every=500, backend=BACKEND,
                                densify=DensifyConfig(enabled=False), model_options=SplatOptions(appearance="affine")))
    gains = json.loads((scene / "gt" / "exposure.json").read_text())["gains"]
    maps = json.loads((run_dir / "appearance.json").read_text())["views"]
    assert len(maps) == 8  # the training views
    learned, true = [], []
    for name, m in maps.items():
        photo = read_image(scene / "images" / name).reshape(-1, 3).astype(np.float64) / 255.0
        assert float((photo >= 1.0).mean()) < 1e-3  # nothing clipped: the gain is all there is to find
        colour = photo.mean(0) / np.array(gains[name])  # the view's mean colour before its gain
        learned.append((np.array(m["matrix"]) @ colour + np.array(m["offset"])) / colour)  # the map's gain there
        true.append(np.array(gains[name]))
    learned, true = np.array(learned), np.array(true)
    error = (learned / learned.mean(0)) / (true / true.mean(0)) - 1
    assert float(np.abs(true / true.mean(0) - 1).max()) > 0.15  # the gains to find are not small
    assert float(np.abs(error).max()) < 0.05, error
    # Ĵ is appearance-free: a 20 % gain on one training view's map changes that view's photo only
    from pipelines.io.ply import read_gaussian_ply
    from pipelines.model.registry import SPECS
    from pipelines.train.config import config_from_record

    cfg = config_from_record(json.loads((run_dir / "manifest.json").read_text())["config"], work)
    dataset = load_dataset(work / "calibrate", load_images=False)
    model = SPECS["3dgs"].build(read_gaussian_ply(work / "seed" / "gaussians_init.ply"), dataset, cfg)
    model.load_state_dict(_final(run_dir))
    view = dataset.names.index("0003.png")
    camera = camera_from_view(dataset.views[view])
    with torch.no_grad():
        before = model.render(camera, sh_degree=0, backend=BACKEND, components=True)
        photo_before = model.photo(before, view)
        model.appearance.deviation[model.appearance.slot[view], :, :3] += 0.2 * torch.eye(3) * 8 / 7
        after = model.render(camera, sh_degree=0, backend=BACKEND, components=True)
        photo_after = model.photo(after, view)
    assert torch.equal(before.clean, after.clean) and torch.equal(before.rgb, after.rgb)
    torch.testing.assert_close(photo_after - photo_before, 0.2 * before.rgb, rtol=1e-4, atol=1e-5)
