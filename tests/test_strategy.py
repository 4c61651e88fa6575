"""Density control: the schedule at exact steps, and the grow/prune surgery on parameters and Adam moments."""

from __future__ import annotations

import math

import pytest
import torch

from pipelines.model.gaussians import PARAM_NAMES
from pipelines.model.strategy import DensifyConfig, DensityStrategy


def test_schedule_fires_at_exactly_the_3dgs_steps():
    cfg = DensifyConfig()
    steps = range(0, 30_001)
    # gsplat 1.5.3 wrote `step % n == 0 & step > 0`, which never fires; this one must
    assert [s for s in steps if cfg.resets_opacity(s)] == [3000, 6000, 9000, 12000]
    refines = [s for s in steps if cfg.refines(s)]
    assert refines[0] == 600 and refines[-1] == 14_900 and len(refines) == 144
    assert all(s % 100 == 0 for s in refines)
    assert cfg.collects_stats(14_999) and not cfg.collects_stats(15_000)
    assert not cfg.prunes_large(3000) and cfg.prunes_large(3001)
    off = DensifyConfig(enabled=False)
    assert not any(off.refines(s) or off.resets_opacity(s) or off.collects_stats(s) for s in steps)


def test_pause_after_reset_skips_refinement():
    cfg = DensifyConfig(pause_after_reset=200)
    refines = {s for s in range(30_001) if cfg.refines(s)}
    assert 3000 not in refines and 3100 not in refines and 3200 in refines and 2900 in refines


def test_scaled_schedule_for_short_runs():
    short = DensifyConfig().scaled_to(3000)
    assert (short.refine_start, short.refine_stop, short.refine_every, short.reset_every) == (50, 1500, 100, 300)
    assert [s for s in range(3001) if short.resets_opacity(s)] == [300, 600, 900, 1200]
    assert DensifyConfig().scaled_to(60_000) == DensifyConfig()


def _params(n: int, log_scale: float = math.log(0.001)) -> torch.nn.ParameterDict:
    g = torch.Generator().manual_seed(0)
    values = {
        "means": torch.randn(n, 3, generator=g), "sh_dc": torch.randn(n, 3, generator=g),
        "sh_rest": torch.randn(n, 15, 3, generator=g), "opacity_logits": torch.full((n,), 2.0),
        "log_scales": torch.full((n, 3), log_scale), "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
    }
    return torch.nn.ParameterDict({k: torch.nn.Parameter(v) for k, v in values.items()})


def _optimizer(params) -> torch.optim.Adam:
    opt = torch.optim.Adam([{"name": k, "params": [params[k]], "lr": 1e-3} for k in PARAM_NAMES], eps=1e-15)
    loss = sum((p * (i + 1)).sum() ** 2 for i, p in enumerate(params.values()))
    loss.backward()
    opt.step()  # non-zero moments to follow
    opt.zero_grad()
    return opt


def _feed(strategy: DensityStrategy, step: int, grads, radii, width=100, height=50):
    means2d = torch.zeros(len(grads), 2, requires_grad=True)
    means2d.grad = torch.tensor(grads, dtype=torch.float32)
    strategy.step_post_backward(step, means2d, torch.tensor(radii, dtype=torch.int32), width, height)


def test_statistics_are_ndc_gradient_norms_of_visible_gaussians():
    s = DensityStrategy(DensifyConfig(), extent=1.0, num_gaussians=3)
    _feed(s, 1, [[3e-6, 4e-6], [1.0, 1.0], [0.0, 1e-6]], [5, 0, 10])
    _feed(s, 2, [[3e-6, 4e-6], [1.0, 1.0], [0.0, 0.0]], [5, 0, 20])
    # NDC gradient = pixel gradient × (W/2, H/2) = (50, 25): ‖(1.5e-4, 1e-4)‖ per step
    assert s.state["grad2d"][0] == pytest.approx(2 * math.hypot(1.5e-4, 1e-4))
    assert s.state["count"].tolist() == [2, 0, 2]
    assert s.state["grad2d"][1] == 0  # culled: not counted
    assert s.state["max_radii"].tolist() == pytest.approx([0.05, 0.0, 0.2])
    _feed(s, 15_000, [[1.0, 1.0]] * 3, [5, 5, 5])  # after refine_stop: nothing collected
    assert s.state["count"].tolist() == [2, 0, 2]


def test_clone_split_prune_rewrite_params_and_adam_moments():
    n = 4
    params = _params(n)
    params["log_scales"].data[2:] = math.log(0.5)  # 2, 3 large (> 0.01 · extent), 0, 1 small
    params["opacity_logits"].data[1] = -10.0  # transparent -> pruned
    opt = _optimizer(params)
    before = {k: params[k].detach().clone() for k in PARAM_NAMES}
    moments = {k: opt.state[params[k]]["exp_avg"].clone() for k in PARAM_NAMES}
    s = DensityStrategy(DensifyConfig(refine_start=0, refine_every=1), extent=1.0, num_gaussians=n)
    s.state["grad2d"] = torch.tensor([1.0, 0.0, 1.0, 0.0])  # 0 clones, 2 splits
    s.state["count"] = torch.ones(n)
    report = s.step_post_optimizer(1, params, opt, torch.Generator().manual_seed(0))
    assert report == {"cloned": 1, "split": 1, "pruned": 1}
    # rows: kept originals 0, 3; clone of 0; two children of 2
    assert params["means"].shape[0] == 5
    for k in PARAM_NAMES:
        p = params[k]
        assert opt.param_groups[PARAM_NAMES.index(k)]["params"][0] is p
        state = opt.state[p]
        assert state["exp_avg"].shape == p.shape and state["exp_avg_sq"].shape == p.shape
        torch.testing.assert_close(state["exp_avg"][:2], moments[k][[0, 3]], rtol=0, atol=0)
        assert not state["exp_avg"][2:].any() and not state["exp_avg_sq"][2:].any()
        if k != "means" and k != "log_scales":
            torch.testing.assert_close(p[2], before[k][0], rtol=0, atol=0)  # the clone is a copy
            torch.testing.assert_close(p[3:], before[k][[2, 2]], rtol=0, atol=0)
    torch.testing.assert_close(params["means"][2], before["means"][0], rtol=0, atol=0)
    torch.testing.assert_close(params["log_scales"][3:], torch.log(torch.exp(before["log_scales"][[2, 2]]) / 1.6))
    offsets = params["means"][3:] - before["means"][2]
    assert offsets.norm(dim=-1).max() < 3 * 0.5 * math.sqrt(3) and offsets.abs().sum() > 0
    assert s.state["grad2d"].shape == (5,) and not s.state["count"].any()
    # the optimiser still steps on the new shapes
    sum(p.sum() for p in params.values()).backward()
    opt.step()


def test_large_gaussians_pruned_only_after_first_reset():
    params = _params(3)
    params["log_scales"].data[0] = math.log(0.005)
    opt = _optimizer(params)
    s = DensityStrategy(DensifyConfig(refine_start=0, refine_every=1, reset_every=10), extent=1.0, num_gaussians=3)
    s.state["max_radii"] = torch.tensor([0.5, 0.01, 0.01])  # 0: big on screen
    params["log_scales"].data[1] = math.log(0.2)  # 1: big in the world (> 0.1 · extent)
    assert s.step_post_optimizer(9, params, opt, torch.Generator())["pruned"] == 0
    s.state["max_radii"] = torch.tensor([0.5, 0.01, 0.01])
    assert s.step_post_optimizer(11, params, opt, torch.Generator())["pruned"] == 2
    assert params["means"].shape[0] == 1


def test_opacity_reset_clamps_and_zeroes_opacity_moments_only():
    params = _params(3)
    params["opacity_logits"].data = torch.tensor([2.0, -6.0, 0.0])
    opt = _optimizer(params)
    sh_moment = opt.state[params["sh_dc"]]["exp_avg"].clone()
    s = DensityStrategy(DensifyConfig(refine_start=5000), extent=1.0, num_gaussians=3)  # no refine at 3000
    assert s.step_post_optimizer(3000, params, opt, torch.Generator()) == {"reset": 1}
    alpha = torch.sigmoid(params["opacity_logits"])
    torch.testing.assert_close(alpha, torch.tensor([0.01, torch.sigmoid(torch.tensor(-6.0)).item(), 0.01]))
    assert not opt.state[params["opacity_logits"]]["exp_avg"].any()
    torch.testing.assert_close(opt.state[params["sh_dc"]]["exp_avg"], sh_moment, rtol=0, atol=0)
    assert s.step_post_optimizer(2999, params, opt, torch.Generator()) == {}


def test_hooks_fire_on_schedule_in_a_loop():
    cfg = DensifyConfig(refine_start=5, refine_stop=40, refine_every=10, reset_every=20)
    params = _params(8)
    opt = _optimizer(params)
    s = DensityStrategy(cfg, extent=100.0, num_gaussians=8)
    fired = {}
    for step in range(1, 61):
        n = params["means"].shape[0]
        _feed(s, step, [[1e-3, 0.0]] * n, [3] * n)
        report = s.step_post_optimizer(step, params, opt, torch.Generator().manual_seed(step))
        if report:
            fired[step] = sorted(report)
    assert fired == {10: ["cloned", "pruned", "split"], 20: ["cloned", "pruned", "reset", "split"],
                     30: ["cloned", "pruned", "split"]}
    assert params["means"].shape[0] == 64  # every Gaussian cloned three times


def test_growth_cap_keeps_strongest_gradients():
    params = _params(4)
    opt = _optimizer(params)
    s = DensityStrategy(DensifyConfig(refine_start=0, refine_every=1, max_gaussians=6), extent=1.0, num_gaussians=4)
    s.state["grad2d"] = torch.tensor([1.0, 4.0, 3.0, 2.0])
    s.state["count"] = torch.ones(4)
    before = params["means"].detach().clone()
    assert s.step_post_optimizer(1, params, opt, torch.Generator())["cloned"] == 2
    assert params["means"].shape[0] == 6
    torch.testing.assert_close(params["means"][4:], before[[1, 2]], rtol=0, atol=0)


def test_state_round_trip():
    s = DensityStrategy(DensifyConfig(), extent=1.0, num_gaussians=2)
    _feed(s, 1, [[1.0, 2.0], [0.0, 0.0]], [4, 0])
    t = DensityStrategy(DensifyConfig(), extent=1.0, num_gaussians=2)
    t.load_state_dict(s.state_dict())
    for k in s.state:
        assert torch.equal(s.state[k], t.state[k])
