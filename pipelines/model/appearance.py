"""Per-view appearance (SPEC §4, ``--appearance affine``): an affine colour map of each training view's render.

Real cameras change exposure and white balance from photo to photo. With ``affine`` each training view v
has a 3×3 matrix M_v and an offset b_v, applied to the rendered photo only,

    C'_v = M_v C_v + b_v,

identity and 0 at the start, with an L2 pull toward them (``pull``: the weight of ‖M_v − I‖² + ‖b_v‖²,
summed over the 12 numbers) that also fixes what the photos alone leave open: one colour change of the
whole scene undone by every M_v. The clean render Ĵ and the medium never see M_v, so they stay one scene
for every view; test and validation views use the identity.

Each view's numbers are a parameter of their own, so a view that was not rendered in a step has no
gradient and Adam leaves it (and its moments) alone, as nerfstudio's per-image embeddings.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

APPEARANCES = ("none", "affine")


class ViewAppearance:
    """M_v and b_v of each training view, as one [3, 4] parameter per view: [M_v | b_v]."""

    def __init__(self, views: list[int], device: torch.device | str = "cpu"):
        self.views = [int(v) for v in views]
        self.slot = {v: k for k, v in enumerate(self.views)}
        eye = torch.cat([torch.eye(3), torch.zeros(3, 1)], dim=1)
        self.params = [torch.nn.Parameter(eye.clone().to(device)) for _ in self.views]

    def to(self, device: torch.device | str) -> "ViewAppearance":
        self.params = [torch.nn.Parameter(p.detach().to(device)) for p in self.params]
        return self

    def apply(self, rgb: Tensor, view: int) -> Tensor:  # [H, W, 3] -> [H, W, 3]
        """C'_v = M_v C_v + b_v for a training view; any other view's render unchanged."""
        k = self.slot.get(int(view))
        if k is None:
            return rgb
        p = self.params[k].to(rgb.dtype)
        return rgb @ p[:, :3].T + p[:, 3]

    def pull(self, view: int) -> Tensor | None:
        """‖M_v − I‖² + ‖b_v‖² of a training view (None for any other)."""
        k = self.slot.get(int(view))
        if k is None:
            return None
        p = self.params[k]
        eye = torch.eye(3, dtype=p.dtype, device=p.device)
        return ((p[:, :3] - eye) ** 2).sum() + (p[:, 3] ** 2).sum()

    def matrices(self) -> dict[int, tuple[list[list[float]], list[float]]]:
        """view index -> (M_v, b_v) as lists (the run's appearance.json)."""
        return {v: ([[float(x) for x in row] for row in p[:, :3].detach().cpu()],
                    [float(x) for x in p[:, 3].detach().cpu()]) for v, p in zip(self.views, self.params)}

    def state_dict(self) -> dict[str, Any]:
        return {"views": list(self.views), "affine": torch.stack([p.detach().clone() for p in self.params])
                if self.params else torch.zeros(0, 3, 4)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        views = [int(v) for v in state["views"]]
        if views != self.views:
            raise ValueError(f"checkpoint has the appearance of {len(views)} training views, this run "
                             f"{len(self.views)} (another split?)")
        device = self.params[0].device if self.params else torch.device("cpu")
        self.params = [torch.nn.Parameter(a.to(device).clone()) for a in state["affine"]]
