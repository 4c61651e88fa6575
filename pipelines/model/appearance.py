"""Per-view appearance (SPEC §4, ``--appearance affine``): an affine colour map of each training view's render.

Real cameras change exposure and white balance from photo to photo. With ``affine`` each training view v
has a 3×3 matrix M_v and an offset b_v, applied to the rendered photo only,

    C'_v = M_v C_v + b_v,

identity and 0 at the start, with an L2 pull toward them (``pull``: the weight of ‖M_v − I‖² + ‖b_v‖²,
summed over the 12 numbers). The clean render Ĵ and the medium never see M_v, so they stay one scene for
every view; test and validation views use the identity.

The photos alone leave one thing open: a colour change of the whole scene undone by every view's map
(scene G⁻¹(c − h), maps M_v G, M_v h + b_v). An L2 pull alone settles it where offsets are cheapest, which
measured on a jittered scene darkened every view's map by about 17 % and brightened the scene to match,
so that test views, rendered with the identity, came out too bright. So the maps are made to average to
the identity by construction: each view has a raw deviation P_v ([3, 4], zero at the start) and its map
is [M_v | b_v] = [I | 0] + P_v − mean_u P_u. The scene's colours are then those of the average camera,
and the pull acts on the centred deviations.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

APPEARANCES = ("none", "affine")
APPEARANCE_INITS = ("tracks", "identity")


class ViewAppearance:
    """[M_v | b_v] of each training view, from one [V, 3, 4] parameter of raw deviations."""

    def __init__(self, views: list[int], device: torch.device | str = "cpu", gains: dict | None = None):
        """``gains`` (view -> RGB gain [3], e.g. `view_gains.estimate_view_gains`): each map starts at
        diag(g_v) (centred: at diag(g_v / mean g)); the identity without."""
        self.views = [int(v) for v in views]
        self.slot = {v: k for k, v in enumerate(self.views)}
        start = torch.zeros(len(self.views), 3, 4)
        for k, v in enumerate(self.views):
            if gains is not None and v in gains:
                start[k, :, :3] = torch.diag(torch.as_tensor(gains[v], dtype=torch.float32) - 1.0)
        self.deviation = torch.nn.Parameter(start.to(device))

    @property
    def params(self) -> list[torch.nn.Parameter]:
        return [self.deviation]

    def to(self, device: torch.device | str) -> "ViewAppearance":
        self.deviation = torch.nn.Parameter(self.deviation.detach().to(device))
        return self

    def _centred(self) -> Tensor:  # [V, 3, 4]
        return self.deviation - self.deviation.mean(dim=0, keepdim=True)

    def _map(self, k: int) -> Tensor:  # [3, 4]
        eye = torch.eye(3, 4, dtype=self.deviation.dtype, device=self.deviation.device)
        return eye + self._centred()[k]

    def apply(self, rgb: Tensor, view: int) -> Tensor:  # [H, W, 3] -> [H, W, 3]
        """C'_v = M_v C_v + b_v for a training view; any other view's render unchanged."""
        k = self.slot.get(int(view))
        if k is None:
            return rgb
        p = self._map(k).to(rgb.dtype)
        return rgb @ p[:, :3].T + p[:, 3]

    def pull(self, view: int) -> Tensor | None:
        """‖M_v − I‖² + ‖b_v‖² of a training view (None for any other)."""
        k = self.slot.get(int(view))
        if k is None:
            return None
        return (self._centred()[k] ** 2).sum()

    @torch.no_grad()
    def matrices(self) -> dict[int, tuple[list[list[float]], list[float]]]:
        """view index -> (M_v, b_v) as lists (the run's appearance.json)."""
        out = {}
        for k, v in enumerate(self.views):
            p = self._map(k).cpu()
            out[v] = ([[float(x) for x in row] for row in p[:, :3]], [float(x) for x in p[:, 3]])
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"views": list(self.views), "deviation": self.deviation.detach().clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        views = [int(v) for v in state["views"]]
        if views != self.views:
            raise ValueError(f"checkpoint has the appearance of {len(views)} training views, this run "
                             f"{len(self.views)} (another split?)")
        self.deviation = torch.nn.Parameter(state["deviation"].to(self.deviation.device).clone())
