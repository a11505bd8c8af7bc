"""A box-pushing-shaped episode batch for the logging tests and benchmarks, when the MuJoCo task is not at hand."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

#: what the synthetic episodes draw (BoxPushingEnv.render_spec's shape)
SYNTHETIC_RENDER = {
    "frames": {"box": {"position": "box_pos", "orientation": "box_quat"}},
    "targets": {"goal": {"position": "goal_pos", "orientation": "goal_quat", "marker": [0.05, 0.05, 0.01]}},
    "paths": {"rod_tip": "rod_tip_pos"},
}


def synthetic_episodes(
    num_envs: int = 2,
    num_steps: int = 100,
    num_dof: int = 7,
    num_bodies: int = 10,
    *,
    obs_dim: int = 12,
    context_dim: int = 4,
    seed: int = 0,
) -> tuple[TensorDict, list[str], list[dict]]:
    """A box-pushing-shaped episode TensorDict ``[N]`` with its body names and render geoms (shapes as
    docs/interfaces.md); log them with ``render=SYNTHETIC_RENDER``.

    Returns:
        (episodes, body_names, geoms).
    """
    g = torch.Generator().manual_seed(seed)
    N, T, D, B = num_envs, num_steps, num_dof, num_bodies

    def randn(*shape):
        return torch.randn(*shape, generator=g)

    def unit_quat(*shape):
        q = randn(*shape, 4)
        return q / q.norm(dim=-1, keepdim=True)

    t = torch.linspace(0, 1, T + 1)
    pos = 0.3 * torch.sin(2 * math.pi * t)[None, :, None] * randn(N, 1, D) + 0.01 * randn(N, T + 1, D)
    vel = torch.gradient(pos, dim=1)[0] * T
    reward = -randn(N, T).abs()
    done = torch.zeros(N, T, dtype=torch.bool)
    done[:, -1] = True
    episodes = TensorDict(
        {
            "observation": randn(N, T + 1, obs_dim),
            "reward": reward,
            "done": done,
            "pos": pos,
            "vel": vel,
            "pos_des": pos[:, 1:] + 0.01 * randn(N, T, D),
            "vel_des": vel[:, 1:] + 0.01 * randn(N, T, D),
            "action": randn(N, T, D),
            "episode_return": reward.sum(-1),
            "success": torch.arange(N) % 2 == 0,
            "unstable": torch.zeros(N, dtype=torch.bool),
            "context": randn(N, context_dim),
            "box_pos": torch.tensor([0.5, 0.0, 0.02]) + 0.05 * randn(N, T + 1, 3),
            "box_quat": unit_quat(N, T + 1),
            "goal_pos": torch.tensor([0.6, 0.2, 0.02]) + 0.05 * randn(N, 3),
            "goal_quat": unit_quat(N),
            "rod_tip_pos": torch.cumsum(0.01 * randn(N, T + 1, 3), dim=1),
            "final_pos_error": randn(N).abs(),
            "final_rot_error": randn(N).abs(),
            "energy": randn(N).abs(),
            "jerk": randn(N).abs(),
            "body_pos": randn(N, T + 1, B, 3),
            "body_quat": unit_quat(N, T + 1, B),
        },
        batch_size=[N],
    )
    body_names = [f"link{b}" for b in range(B - 2)] + ["rod", "box"][: max(0, B - (B - 2))]
    body_names = body_names[:B]
    geoms = [
        {"name": f"link{b}_geom", "body": f"link{b}", "type": "capsule", "size": [0.05, 0.1],
         "pos": [0.0, 0.0, 0.1], "quat": [1.0, 0.0, 0.0, 0.0], "rgba": [0.8, 0.8, 0.8, 1.0]}
        for b in range(min(B - 2, 3))
    ]
    geoms += [
        {"name": "rod_geom", "body": "rod", "type": "cylinder", "size": [0.01, 0.1],
         "pos": [0.0, 0.0, 0.0], "quat": [1.0, 0.0, 0.0, 0.0], "rgba": [0.2, 0.2, 0.9, 1.0]},
        {"name": "box_geom", "body": "box", "type": "box", "size": [0.05, 0.05, 0.01],
         "pos": [0.0, 0.0, 0.0], "quat": [1.0, 0.0, 0.0, 0.0], "rgba": [0.9, 0.3, 0.2, 1.0]},
        {"name": "tip", "body": "rod", "type": "sphere", "size": [0.015],
         "pos": [0.0, 0.0, 0.1], "quat": [1.0, 0.0, 0.0, 0.0], "rgba": [0.1, 0.1, 0.1, 1.0]},
        {"name": "table", "body": "world", "type": "box", "size": [0.5, 0.5, 0.01],
         "pos": [0.5, 0.0, -0.01], "quat": [1.0, 0.0, 0.0, 0.0], "rgba": [0.7, 0.6, 0.5, 1.0]},
    ]
    return episodes, body_names, geoms
