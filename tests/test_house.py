"""The house rules of docs/development.md, checked on the source itself.

- No import circle: every ``import`` of a project module (inside functions too, where circles used to
  hide) is an edge; the graph of modules must have no cycle, and each module must import alone.
- The arrows between the rooms run one way (commands → stages → library → common; the rasterizer knows
  no model, the losses nothing, the formats no model).
- Source files stay under 600 lines, the train loop's functions under 120.
- A model is one file: a toy model in a package of its own, known to the tool only through the
  ``scatter_recon.models`` entry point, trains, renders and evaluates through the ordinary commands, and
  its option appears in ``train --help``.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from .test_train import BACKEND, CLI, REPO, _copy_scene, _env, make_workspace

PACKAGES = ("pipelines", "scattercli")


def _modules() -> dict[str, tuple[Path, bool]]:
    """module name → (file, whether it is a package's __init__)."""
    out = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return out


def _imports(name: str, path: Path, is_package: bool, modules) -> set[str]:
    """The project modules ``name`` imports anywhere in its body (not under ``if TYPE_CHECKING``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for n in ast.walk(node)}
    found = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = alias.name
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target:
                    found.add(target)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in modules:
                    found.add(sub)
                elif target in modules:
                    found.add(target)
    found.discard(name)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, is_package, modules) for name, (path, is_package) in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), and modules that import themselves."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_circle_closed_inside_a_function(tmp_path):
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
    # a function-local import is an edge like any other; one under TYPE_CHECKING is not
    modules = {"pkg": (None, True), "pkg.x": (None, False), "pkg.y": (None, False), "pkg.z": (None, False)}
    source = tmp_path / "x.py"
    source.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import z\n"
                      "def f():\n    from .y import g\n")
    assert _imports("pkg.x", source, False, modules) == {"pkg.y"}


def test_no_import_circle_remains():
    cycles = _cycles(_graph())
    assert cycles == [], f"import circles: {cycles}"


# room → the rooms it may import (stages are the modules pipelines/<stage>.py; "pipelines" is the package's
# __init__, which holds the version)
LIBRARY = {"common", "scene", "model", "raster", "losses", "metrics", "io", "synth", "hazelines"}
ALLOWED = {
    "common": {"pipelines"},
    "losses": set(),
    "raster": {"common"},
    "io": {"common"},
    "hazelines": {"common"},
    "metrics": {"common", "io"},
    "scene": {"common", "io", "raster", "hazelines"},
    "synth": {"common", "io", "raster", "model"},
    "model": {"common", "io", "raster", "losses", "metrics", "scene", "hazelines"},
    "train": {"pipelines"} | LIBRARY,
    "stage": {"pipelines", "train"} | LIBRARY,
    "bench": {"pipelines", "train", "stage"} | LIBRARY,  # the stage that runs the other stages
    "scattercli": {"pipelines", "train", "stage", "bench"} | LIBRARY,
}


def _room(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "scattercli":
        return "scattercli"
    if len(parts) == 1:
        return "pipelines"
    if (REPO / "pipelines" / parts[1]).is_dir():
        return parts[1]
    return "bench" if parts[1] == "bench" else "stage"


def test_arrows_between_the_rooms_run_one_way():
    wrong = sorted(f"{a} ({_room(a)}) imports {b} ({_room(b)})" for a, targets in _graph().items() for b in targets
                   if _room(a) != _room(b) and _room(b) not in ALLOWED[_room(a)])
    assert wrong == []
    # a stage may not reach into another stage (bench excepted): what two stages share is library
    stages = [m for m in _graph() if _room(m) == "stage"]
    crossing = [(a, b) for a in stages for b in _graph()[a] if _room(b) == "stage"]
    assert crossing == []


def test_every_module_imports_on_its_own():
    """Each project module imported alone in a fresh child (forked from an interpreter that holds only the
    third-party packages, so that a hundred imports do not each pay for torch): an order-dependent import,
    the way a circle fails at import time, breaks here."""
    names = sorted(_modules())
    script = textwrap.dedent("""
        import importlib, os, sys, traceback
        import numpy, torch, click, rich, cv2  # third-party, imported once before the children fork
        failed = []
        for name in sys.argv[1:]:
            pid = os.fork()
            if pid == 0:
                try:
                    importlib.import_module(name)
                except BaseException:
                    traceback.print_exc()
                    os._exit(1)
                os._exit(0)
            _, status = os.waitpid(pid, 0)
            if status != 0:
                failed.append(name)
        print("FAILED", *failed)
        sys.exit(1 if failed else 0)
    """)
    done = subprocess.run([sys.executable, "-c", script, *names], env=_env(), cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    assert done.stdout.strip() == "FAILED"


def test_files_and_loop_functions_stay_small():
    sources = [p for package in PACKAGES for p in (REPO / package).rglob("*.py")]
    sources += sorted(p for room in ("raster", "model") for p in (REPO / "pipelines" / room / "csrc").glob("*.[ch]*"))
    long_files = {str(p.relative_to(REPO)): n for p in sources if (n := len(p.read_text().splitlines())) > 600}
    assert long_files == {}
    loop = REPO / "pipelines" / "train" / "loop.py"
    lengths = {node.name: node.end_lineno - node.lineno + 1 for node in ast.walk(ast.parse(loop.read_text()))
               if isinstance(node, ast.FunctionDef)}
    assert lengths and max(lengths.values()) <= 120, sorted(lengths.items(), key=lambda kv: -kv[1])[:3]
    assert len(loop.read_text().splitlines()) <= 500


def test_the_loop_names_no_model():
    text = (REPO / "pipelines" / "train" / "loop.py").read_text()
    for name in ("3dgs", "hybrid", "full", "nerf"):
        assert f'"{name}"' not in text and f"'{name}'" not in text, name


# ---------------------------------------------------------------- a model from another package

TOY_MODULE = '''
"""A toy scene model for scatter-recon: one learned colour everywhere, at one depth."""
from dataclasses import dataclass, replace

import torch

from pipelines.model.base import ModelHooks, ModelOptions, ModelSpec, Render, option


@dataclass(frozen=True)
class ToyOptions(ModelOptions):
    level: float = option(0.5, "--toy-level", "Grey level the toy colour starts at.")
    depth: float = 3.0  # recorded, not a flag

    def check(self):
        if not 0 <= self.level <= 1:
            raise ValueError(f"--toy-level must be in [0, 1], got {self.level}")


class ToyModel(ModelHooks):
    name = "toy"
    gaussians = None
    num_gaussians = 0

    def __init__(self, options):
        self.options = options
        self.device = torch.device("cpu")
        self.color = torch.nn.Parameter(torch.full((3,), float(options.level)))

    @property
    def num_parameters(self):
        return 3

    def to(self, device):
        self.device = torch.device(device)
        self.color = torch.nn.Parameter(self.color.detach().to(self.device))
        return self

    def render(self, camera, *, sh_degree=0, backend="auto", components=False):
        h, w = camera.height, camera.width
        rgb = self.color.expand(h, w, 3)
        ones = torch.ones(h, w, 1, device=self.device)
        out = Render(rgb=rgb, alpha=ones, depth=ones * self.options.depth)
        if components:
            out = replace(out, clean=rgb, surface=rgb, medium=torch.zeros_like(rgb),
                          transmission=torch.ones_like(rgb))
        return out

    def param_groups(self):
        return [{"name": "toy_color", "params": [self.color], "lr": 0.05}]

    def state_dict(self):
        return {"color": self.color.detach().clone()}

    def load_state_dict(self, state):
        self.color = torch.nn.Parameter(state["color"].to(self.device).clone())

    def to_ply(self):
        return None


SPEC = ModelSpec(name="toy", summary="a uniform learned colour (a plugin test)",
                 build=lambda init, dataset, cfg: ToyModel(cfg.model_options), options=ToyOptions,
                 has_gaussians=False)
'''


@pytest.fixture(scope="module")
def toy_package(tmp_path_factory) -> Path:
    """A package of its own, installed only by being on the path with its dist-info (its entry point)."""
    root = tmp_path_factory.mktemp("toy_site")
    (root / "toy_scatter_model.py").write_text(TOY_MODULE)
    info = root / "toy_scatter_model-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-scatter-model\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[scatter_recon.models]\ntoy = toy_scatter_model:SPEC\n")
    return root


def _toy_env(toy_package: Path) -> dict[str, str]:
    env = _env()
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(toy_package)])
    return env


def _cli(env, *args, timeout=300):
    return subprocess.run([*CLI, *args], env=env, capture_output=True, text=True, timeout=timeout)


def test_a_model_from_an_entry_point_trains_renders_and_evaluates(toy_package, tmp_path):
    env = _toy_env(toy_package)
    plain = _cli(_env(), "train", "--help")
    assert plain.returncode == 0 and "--toy-level" not in plain.stdout  # only the entry point adds it
    shown = _cli(env, "train", "--help")
    assert shown.returncode == 0, shown.stderr
    assert "--toy-level FLOAT" in shown.stdout and "toy: Grey level the toy colour starts at. [0.5]" in \
        " ".join(shown.stdout.split())
    assert "toy, a uniform learned colour" in " ".join(shown.stdout.split())

    work = _copy_scene(make_workspace(tmp_path / "scene"), tmp_path / "work")
    refused = _cli(env, "train", str(work), "--model", "3dgs", "--toy-level", "0.2")
    assert refused.returncode == 2 and "--model 3dgs does not take --toy-level (it applies to toy)" in refused.stderr
    bad = _cli(env, "train", str(work), "--model", "toy", "--toy-level", "2")
    assert bad.returncode == 2 and "--toy-level must be in [0, 1], got 2.0" in bad.stderr

    done = _cli(env, "train", str(work), "--model", "toy", "--toy-level", "0.1", "--max-steps", "40",
                "--eval-every", "0", "--checkpoint-every", "20", "--backend", BACKEND)
    assert done.returncode == 0, done.stderr
    run_dir = work / "train" / "toy"
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "done"
    assert manifest["config"]["model_options"] == {"level": 0.1, "depth": 3.0}
    assert manifest["config"]["densify"]["enabled"] is False  # no Gaussians: no density control
    # it really trained: the colour moved from its start and the photometric loss fell
    from pipelines.common.checkpoint import latest_checkpoint, load_checkpoint
    from pipelines.scene.dataset import load_dataset

    color = load_checkpoint(latest_checkpoint(run_dir / "ckpts"))["model"]["color"]
    assert float((color - 0.1).abs().max()) > 0.02
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 40 and rows[-1]["loss"] < rows[0]["loss"]
    dataset = load_dataset(work / "calibrate")
    # up to date the second time (its record reads back through the spec)
    again = _cli(env, "train", str(work), "--model", "toy", "--toy-level", "0.1", "--max-steps", "40",
                 "--eval-every", "0", "--checkpoint-every", "20", "--backend", BACKEND)
    assert again.returncode == 0 and "up to date, skipped" in again.stderr

    rendered = _cli(env, "render", str(work), "--run", "toy", "--path", "none", "--backend", BACKEND)
    assert rendered.returncode == 0, rendered.stderr
    import cv2

    name = dataset.views[dataset.split("test")[0]].name
    image = cv2.imread(str(work / "render" / "toy" / "test" / "rgb" / (Path(name).stem + ".png")))[:, :, ::-1]
    assert np.abs(image.reshape(-1, 3).mean(0) / 255 - color.numpy()).max() < 2 / 255  # the learned colour
    evaluated = _cli(env, "eval", str(work), "--run", "toy", "--no-lpips", "--backend", BACKEND)
    assert evaluated.returncode == 0, evaluated.stderr
    metrics = json.loads((work / "eval" / "toy" / "metrics.json").read_text())
    assert metrics["model"] == "toy" and 0 < metrics["psnr"] < 100


def test_a_broken_plugin_is_left_out_with_a_warning(tmp_path):
    root = tmp_path / "site"
    info = root / "broken_scatter_model-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-scatter-model\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[scatter_recon.models]\nbroken = no_such_module:SPEC\n"
                                           "3dgs = toy_clash:SPEC\n")
    (root / "toy_clash.py").write_text(TOY_MODULE.replace('name="toy"', 'name="3dgs"'))
    env = _env()
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(root)])
    shown = _cli(env, "train", "--help")
    assert shown.returncode == 0, shown.stderr
    assert "model plugin 'broken'" in shown.stderr and "could not be loaded" in shown.stderr
    assert "takes the name '3dgs' of another model" in shown.stderr
    assert "--toy-level" not in shown.stdout


def test_models_options_come_from_their_specs_once():
    """Each flag of train's model options is declared by a spec; hybrid and full share theirs, the three
    Gaussian models share the appearance's, nerf's are its own."""
    from pipelines.model.registry import SPECS
    from scattercli.commands.train import MODEL_FLAGS

    assert [flag.name for _, flag in SPECS["3dgs"].flags()] == ["--appearance", "--appearance-lr", "--appearance-pull",
                                                                "--appearance-init"]
    assert set(MODEL_FLAGS["--appearance"].fields) == {"3dgs", "hybrid", "full"}
    assert set(MODEL_FLAGS["--medium"].fields) == {"hybrid", "full"}
    assert set(MODEL_FLAGS["--no-hl"].fields) == {"full"}
    assert set(MODEL_FLAGS["--ray-batch"].fields) == {"nerf"}
    names = [flag.name for spec in SPECS.values() for _, flag in spec.flags()]
    assert {entry.flag.name for entry in MODEL_FLAGS.values()} == set(names)
    # the command line of a model's options gives back those options
    from scattercli.commands.train import command, config_from_options, model_option_argv
    from pipelines.train.config import TrainConfig, model_spec

    options = model_spec("full").default_options().updated({"kind": "water", "microflake": False, "hl_batch": 32,
                                                            "appearance": "affine", "hl_form": "paper"})
    argv = model_option_argv(TrainConfig(work=Path("w"), model="full", model_options=options, backend="cpu"))
    assert argv == ["--appearance", "affine", "--medium", "water", "--no-mf", "--hl-form", "paper",
                    "--hl-batch", "32"]
    with command.make_context("train", ["w", "--model", "full", "--backend", "cpu", *argv]) as ctx:
        assert config_from_options(ctx.params).model_options == options
