"""Differential motion predictor and contact-gated state fusion (paper §III-C, Eq. 5).

φ_motion is a small CNN on ΔI_t = T(I_t) - T(I_{t-N}) (T: resize + normalise) giving m_t ∈ R^d,
pretrained to predict the target's future position and velocity. With `with_frame` it also sees T(I_t):
a frame difference is 0 wherever nothing moves, so on its own it cannot place a target at rest.
The fused micro-loop state is s~ = concat(s_prop, (1 - c) m). `MicroCamBuffer` is Algorithm 1's
single-frame micro-cam buffer.
Pretrain φ_motion with `python -m lerobot_policy_tidal.cli.pretrain_motion`.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn


class MotionPredictor(nn.Module):
    """φ_motion: (previous frame, current frame) in [0, 1], (B, C, H, W) each -> m (B, motion_dim).

    Input ΔI (3 channels), or with `with_frame` ΔI and T(I_t) (6 channels). `pretrain_head` maps m to the
    normalised target labels (the pretraining loss; the `decoded` motion representation feeds its output).
    """

    def __init__(
        self, motion_dim: int = 64, image_size: int = 64, label_dim: int = 6, with_frame: bool = False
    ):
        super().__init__()
        self.image_size = image_size
        self.with_frame = with_frame

        def block(cin: int, cout: int) -> list[nn.Module]:
            return [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(4, cout), nn.SiLU()]

        # Flatten rather than pool: where the target is in the frame is half of what m must encode.
        self.cnn = nn.Sequential(
            *block(6 if with_frame else 3, 16), *block(16, 32), *block(32, 32), *block(32, 32), nn.Flatten()
        )
        self.proj = nn.Linear(32 * (image_size // 16) ** 2, motion_dim)
        self.pretrain_head = nn.Linear(motion_dim, label_dim)

    def transform(self, frame: Tensor) -> Tensor:
        """T(I): resize to image_size and map [0, 1] to [-1, 1]."""
        if frame.shape[-1] != self.image_size or frame.shape[-2] != self.image_size:
            frame = F.interpolate(
                frame, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False
            )
        return frame * 2.0 - 1.0

    def forward(self, prev: Tensor, curr: Tensor) -> Tensor:
        now = self.transform(curr)
        delta = now - self.transform(prev)  # ΔI_t, exactly 0 for identical frames
        return self.proj(self.cnn(torch.cat([delta, now], dim=1) if self.with_frame else delta))

    def pretrain_loss(self, prev: Tensor, curr: Tensor, labels: Tensor) -> Tensor:
        return F.mse_loss(self.pretrain_head(self(prev, curr)), labels)


def contact_gate(motion: Tensor, contact: Tensor) -> Tensor:
    """(1 - c) m with binary c of shape (B, 1): the cue is zeroed while the gripper holds the target."""
    return (1.0 - contact) * motion


def fuse_state(state: Tensor, motion: Tensor | None, contact: Tensor | None) -> Tensor:
    """Eq. 5: s~ = concat(s_prop, (1 - c) m). Without a motion source, s~ = s_prop."""
    if motion is None:
        return state
    if contact is not None:
        motion = contact_gate(motion, contact)
    return torch.cat([state, motion], dim=-1)


class MicroCamBuffer:
    """Algorithm 1's micro-cam buffer B: pairs the current frame with the frame `lag` calls earlier (lag N).

    Fed on every control call, so whichever call a schedule computes a chunk in, its pair spans N calls, as
    the training pair (p_k, o_k) does. Until `lag` calls have passed since `clear` the partner is the
    episode's first frame (ΔI = 0 at the first call), which is also what training sees at an episode start,
    where lerobot pads frame -N with frame 0.
    """

    def __init__(self, lag: int = 1):
        self._frames: deque[Tensor] = deque(maxlen=lag + 1)

    def clear(self) -> None:
        self._frames.clear()

    def swap(self, frame: Tensor) -> Tensor:
        self._frames.append(frame)
        return self._frames[0]


def load_motion_weights(module: MotionPredictor, path: str | Path) -> None:
    """Load φ_motion's pretrained weights (`pretrain_motion`'s file) into `module`, naming the file and the
    fix where they do not fit."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"TidalConfig.motion_pretrained_path={str(path)!r} does not exist; write it with "
            "`python -m lerobot_policy_tidal.cli.pretrain_motion --dataset-root DIR --out "
            "motion.safetensors`."
        )
    state = load_file(str(path))
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise RuntimeError(
            f"{path} does not match motion_dim/motion_image_size/motion_input of this config (its .json "
            "report "
            f"beside it names the settings it was pretrained with): {err}"
        ) from err
