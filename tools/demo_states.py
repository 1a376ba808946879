"""The seed's demonstration states, as the ladder's controls read a cell's networks on them.

`whirl experiment diagnose` and `placebo` evaluate a cell's critic or actor on its seed's successful
demonstrations, with the prior's action there (temporal ensembling along each episode, as replay fills it). On an
image ladder the prior and the critic encoder also see the cameras: each row's images are read from the recorded
sessions as replay reads them (`learning.images.transition_images`: per camera the newest frame captured before
the step), and a row without a frame of every camera is left out, as replay leaves it out (`dropped`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from torch import Tensor

    from learning.arm_carry import ArmCarry
    from learning.images import TransitionImages
    from teleop.record.reader import TransitionBatch


@dataclass(frozen=True)
class DemoStates:
    obs: NDArray[np.float64]  # (N, D) o_t
    action: NDArray[np.float64]  # (N, 22) the demonstrator's executed action
    a_bc: NDArray[np.float64]  # (N, 22) the prior's action at o_t (with an increment arm residual: the base)
    images: NDArray[np.uint8] | None  # (N, C, 3, H, W) at o_t; None where the ladder sees no cameras
    dropped: int  # rows left out for want of a frame

    def __len__(self) -> int:
        return len(self.obs)

    def encode(self, agent: Any) -> Tensor:
        """z = E(o) (N, d_z) of `agent`'s encoder on these states, without gradient; with an image encoder
        it sees the rows' images (the prior's images alone are not the encoder's: a state encoder gets none)."""
        import torch

        sees = agent.encoder.images is not None
        with torch.no_grad():
            obs = torch.as_tensor(self.obs, dtype=torch.float32)
            if not sees or self.images is None:
                return agent.encode(obs)
            out = [
                agent.encode(obs[i : i + 256], images=torch.from_numpy(self.images[i : i + 256]))
                for i in range(0, len(self), 256)
            ]  # (in chunks: the image trunks' activations of every row at once would be gigabytes)
            return torch.cat(out)


def recorded_inputs(
    batch: TransitionBatch, agent: Any, carry: ArmCarry | None = None
) -> tuple[NDArray[np.float64], TransitionImages | None]:
    """(the prior's actions at every row of `batch` (`prior_actions` with `agent`'s prior, `carry` as there), the
    rows' images where the agent sees cameras, else None): what a control reads a recorded batch with."""
    from learning.images import transition_images
    from learning.replay import prior_actions

    imgs = transition_images(batch, agent.image_config) if agent.cameras else None
    a_bc, _ = prior_actions(batch, agent.prior, carry, imgs)
    return a_bc, imgs


def demo_states(batch: TransitionBatch, agent: Any, carry: ArmCarry | None = None) -> DemoStates:
    """The states of `batch` with the prior's actions and, where the agent sees cameras, the rows' images
    (`recorded_inputs`)."""
    a_bc, imgs = recorded_inputs(batch, agent, carry)
    if imgs is None:
        return DemoStates(batch.obs, batch.action, a_bc, None, 0)
    keep = imgs.ok
    return DemoStates(batch.obs[keep], batch.action[keep], a_bc[keep], imgs.images[keep], imgs.dropped)
