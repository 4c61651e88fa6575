"""The ``--model`` table: name → `ModelSpec`, one line per built-in model, plus the models of installed
packages.

A package adds a model without touching this repository by naming its spec in the entry-point group
``scatter_recon.models`` (as nerfstudio's ``nerfstudio.method_configs``), e.g. in its pyproject.toml::

    [project.entry-points."scatter_recon.models"]
    toy = "toy_model:SPEC"

The spec's name is the ``--model`` value; its options' flags appear in ``scatter-recon train --help``. A
plugin that fails to load, is not a ModelSpec or takes a built-in name is left out with a warning.
"""

from __future__ import annotations

from importlib.metadata import entry_points

from . import full, hybrid, nerf, splat
from .base import ModelSpec

ENTRY_POINT_GROUP = "scatter_recon.models"

BUILTIN: tuple[ModelSpec, ...] = (
    nerf.SPEC,
    splat.SPEC,
    hybrid.SPEC,
    full.SPEC,
)


def _plugins(taken: set[str]) -> list[ModelSpec]:
    from ..common.console import warn

    found = []
    for point in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda p: p.name):
        try:
            spec = point.load()
        except Exception as exc:  # a broken plugin must not take the command line down with it
            warn(f"model plugin {point.name!r} ({point.value}) could not be loaded: {type(exc).__name__}: {exc}")
            continue
        if not isinstance(spec, ModelSpec):
            warn(f"model plugin {point.name!r} ({point.value}) is not a ModelSpec; left out")
        elif spec.name in taken:
            warn(f"model plugin {point.name!r} ({point.value}) takes the name {spec.name!r} of another model; left out")
        else:
            taken.add(spec.name)
            found.append(spec)
    return found


def _table() -> dict[str, ModelSpec]:
    table = {spec.name: spec for spec in BUILTIN}
    table.update({spec.name: spec for spec in _plugins(set(table))})
    return table


SPECS: dict[str, ModelSpec] = _table()


def get_spec(name: str) -> ModelSpec:
    """The spec of ``--model name`` (a KeyError that lists the models there are)."""
    try:
        return SPECS[name]
    except KeyError:
        raise KeyError(f"unknown model {name!r}; choose one of {', '.join(sorted(SPECS))}") from None
