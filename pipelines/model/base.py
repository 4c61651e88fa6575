"""The model interface: what the train loop, render and eval ask of a model, and how a model declares itself.

A model module (``splat.py``, ``hybrid.py``, ``full.py``, ``nerf.py``, or a third-party package's module
named in the ``scatter_recon.models`` entry-point group) defines a model class that follows `Model` and one
`ModelSpec`: its ``--model`` name, how it is built, its options as one frozen `ModelOptions` dataclass
(defaults, ``--flag`` and help text per field, checks), whether it trains on rays, whether it has Gaussians
and a medium. `registry` is the table of those specs; nothing else names a model.

A model is built from the seed Gaussians, the dataset and the train config; it renders one camera into
named images (`Render`), hands the optimiser its parameter groups (each with a ``name`` and base ``lr``; an
``lr_final`` asks for exponential decay to that value over the run) and round-trips through
``state_dict``. Models with Gaussians expose them as ``gaussians`` (a ParameterDict the density strategy
edits in place).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch
from torch import Tensor

from ..io.ply import GaussianPly
from ..raster import Camera


@dataclass(frozen=True)
class Render:
    rgb: Tensor  # [H, W, 3] what the camera sees (the image the photometric loss compares)
    alpha: Tensor  # [H, W, 1]
    depth: Tensor  # [H, W, 1]
    means2d: Tensor | None = None  # [N, 2] projected centres; .grad holds dL/d(means2d) after backward
    radii: Tensor | None = None  # [N] int32, 0 where culled (both None for a model without Gaussians)
    # With ``components=True`` (SPEC §1): Ĵ, Î_surf, Î_vol and the transmission, each [H, W, 3].
    # Training renders of a medium model carry only the transmission, as its mean over RGB, [H, W, 1].
    clean: Tensor | None = None  # Ĵ = Σ T_i α_i c_i + T_N · (clean colour of what lies beyond: the sky)
    surface: Tensor | None = None  # Î_surf = Σ T_i α_i τ_i c_i
    medium: Tensor | None = None  # Î_vol = Σ T_i α_i (1 − τ_i) A_i + T_N A_∞
    transmission: Tensor | None = None  # Σ T_i α_i τ_i + T_N τ(far)
    # Medium models: the view's medium evaluation (``medium_view.FrustumMedium`` / ``ExactMedium``), so that
    # terms can read τ and S at other points of this view without integrating again.
    medium_view: Any = None


@dataclass(frozen=True)
class RayRender:
    """A batch of rays rendered by a model trained on rays (``rays_per_step``): each [B, C]."""

    rgb: Tensor  # [B, 3]
    depth: Tensor  # [B, 1]
    alpha: Tensor  # [B, 1]
    # other predictions of the same colours (NeRF's coarse network), each added to the loss with weight 1
    aux: dict[str, Tensor] = field(default_factory=dict)


class Model(Protocol):
    """Everything the train loop, render and eval call on a model (`ModelHooks` gives the optional ones)."""

    name: str
    gaussians: torch.nn.ParameterDict | None  # None for a model without Gaussians (no density control)
    device: torch.device  # where its parameters are (and its renders come out)
    # > 0: the model trains on this many rays a step (``train_rays``) instead of one whole view
    rays_per_step: int

    @property
    def num_gaussians(self) -> int: ...
    @property
    def num_parameters(self) -> int: ...  # trainable numbers, for the size line of a model without Gaussians

    def to(self, device: torch.device | str) -> "Model": ...  # move the parameters (before the optimiser)
    def render(self, camera: Camera, *, sh_degree: int, backend: str, components: bool = False) -> Render: ...
    def train_rays(self, views: Tensor, pixels: Tensor) -> RayRender: ...  # views [B], pixels [B, 2] (x, y)
    def param_groups(self) -> list[dict[str, Any]]: ...
    # Called once before training with the views it trains on (models whose terms need the SfM tracks).
    def attach(self, dataset, train_views: list[int]) -> None: ...
    # The image the photometric loss compares with training view ``view``'s photo (the render through that
    # view's appearance, ``--appearance affine``; by default the render itself).
    def photo(self, render: Render, view: int) -> Tensor: ...
    # The render of training view ``view`` -> extra loss terms by name, as (weight, unweighted value);
    # the loop adds weight · value and logs the value as loss_<name>.
    def regularizers(self, render: Render, view: int) -> dict[str, tuple[float, Tensor]]: ...
    def log_values(self) -> dict[str, Any]: ...  # extra metrics.jsonl fields at a logged step
    # Steps of more than one view (``--batch-size``, several ranks): ``begin_batch(size)`` once per step on
    # every rank, then ``begin_view(slot)`` before slot k's render; a model whose terms draw random numbers
    # takes slot k's draws from a stream that depends only on the step and k, so that the same views give
    # the same numbers however the batch is split over ranks. Not called for one-view steps.
    # ``end_batch()`` closes the step; a model whose terms keep per-view caches (``full``) holds their
    # writes until then, so every view of the step reads them as the step began. ``shared_buffers()`` lists
    # those caches: after each step the loop merges the rows each rank wrote into every rank's copy.
    def begin_batch(self, size: int) -> None: ...
    def begin_view(self, slot: int) -> None: ...
    def end_batch(self) -> None: ...
    def shared_buffers(self) -> list[Tensor]: ...
    def artifacts(self) -> dict[str, dict[str, Any]]: ...  # JSON files for the run folder, by name
    # The medium sampled on a regular grid over its box (arrays for medium.npz), None without a medium.
    def medium_grid(self, resolution: int) -> dict[str, np.ndarray] | None: ...
    def state_dict(self) -> dict[str, Any]: ...
    def load_state_dict(self, state: dict[str, Any]) -> None: ...
    def to_ply(self) -> GaussianPly | None: ...  # None: the model has no Gaussians
    # Optional, for models whose whole image is costly: ``render_pixels(camera, pixels [P, 2])`` -> (clean
    # [P, 3], depth [P]) at integer pixels, the same values as in ``render`` (eval uses it for the anchors).


class ModelHooks:
    """The interface's optional hooks as no-ops, for models that have no such thing (no extra terms, no
    logged values or files, no medium, no ray batches)."""

    rays_per_step = 0  # trained on whole views

    def attach(self, dataset, train_views: list[int]) -> None:
        pass

    def train_rays(self, views: Tensor, pixels: Tensor) -> RayRender:
        raise NotImplementedError(f"model {getattr(self, 'name', '?')} renders whole views, not ray batches")

    def photo(self, render, view: int) -> Tensor:
        return render.rgb

    def regularizers(self, render, view: int) -> dict[str, tuple[float, Tensor]]:
        return {}

    def begin_batch(self, size: int) -> None:
        pass

    def begin_view(self, slot: int) -> None:
        pass

    def end_batch(self) -> None:
        pass

    def shared_buffers(self) -> list[Tensor]:
        return []

    def log_values(self) -> dict[str, Any]:
        return {}

    def artifacts(self) -> dict[str, dict[str, Any]]:
        return {}

    def medium_grid(self, resolution: int) -> dict[str, np.ndarray] | None:
        return None


# ---- options ----
@dataclass(frozen=True)
class Flag:
    """How one option field appears on `scatter-recon train`'s command line (the CLI builds it from this)."""

    name: str  # "--medium-grid"
    help: str  # one sentence; the CLI adds the models that take it and the default
    choices: tuple[str, ...] | None = None  # the allowed values of a text option
    sets: bool | None = None  # a flag without a value that sets the (boolean) field to this: --no-hl sets False


def option(default: Any, flag: str | None = None, help: str = "", *, choices: tuple[str, ...] | None = None,
           sets: bool | None = None) -> Any:
    """A field of a `ModelOptions` dataclass; with ``flag``, also a `scatter-recon train` option."""
    metadata = {"flag": Flag(flag, help, tuple(choices) if choices else None, sets)} if flag else {}
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class ModelOptions:
    """Base of a model's options: a frozen dataclass whose fields are made with `option` (all recorded in
    the train manifest under ``model_options``)."""

    def check(self) -> None:
        """A ValueError that names the option and says what is wrong (nothing by default)."""

    def updated(self, values: Mapping[str, Any]) -> "ModelOptions":
        """These options with ``values`` (field → value, as given on the command line) set."""
        return replace(self, **values)

    def for_checkpoint(self) -> "ModelOptions":
        """The options to build the model with when a checkpoint replaces its parameters at once (render,
        eval): whatever the start estimates from the photos can be skipped (by default nothing)."""
        return self


@dataclass(frozen=True)
class ModelSpec:
    """One ``--model``: everything the CLI, the train stage, bench and the run records need to know of it."""

    name: str  # the --model name (and the default run name)
    summary: str  # one line for `scatter-recon train --help`
    # build(seed Gaussians, dataset, resolved TrainConfig) -> the model on the CPU; its options are
    # ``cfg.model_options`` (an instance of ``options``, or None for a model without options)
    build: Callable[[GaussianPly, Any, Any], Model]
    options: type[ModelOptions] | None = None
    # the default options on a device type ("cpu", "cuda") when they differ by device (NeRF's CPU budget)
    device_defaults: Callable[[str], ModelOptions] | None = None
    trains_on_rays: bool = False  # a step is a batch of rays across the views (no --batch-size, one process)
    has_gaussians: bool = True  # density control applies
    has_medium: bool = False  # it separates a medium (clean, medium, transmission images; bench's --medium)

    def default_options(self, device_type: str = "cpu") -> ModelOptions | None:
        if self.options is None:
            return None
        return self.device_defaults(device_type) if self.device_defaults is not None else self.options()

    def options_from_record(self, record: Mapping[str, Any] | None) -> ModelOptions | None:
        """The options recorded in a manifest (a ValueError for fields this version does not know)."""
        if self.options is None or record is None:
            return None
        known = {f.name for f in fields(self.options)}
        unknown = sorted(set(record) - known)
        if unknown:
            raise ValueError(f"model {self.name} has no option {', '.join(unknown)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in record.items()}
        return self.options(**values)

    def flags(self) -> list[tuple[str, Flag]]:
        """(field name, its Flag) of every option that has one, in field order."""
        if self.options is None:
            return []
        return [(f.name, f.metadata["flag"]) for f in fields(self.options) if "flag" in f.metadata]
