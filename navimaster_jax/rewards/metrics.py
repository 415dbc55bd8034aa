"""Host-side means of the reward kernel's outputs for logging (`reward/...` keys of metrics.jsonl)."""

from __future__ import annotations

import jax
import numpy as np

from navimaster_jax.actions.space import Domain
from navimaster_jax.rewards.kernel import RewardInputs


def reward_metrics(
    total: jax.Array, components: dict[str, jax.Array], inputs: RewardInputs, prefix: str = "reward"
) -> dict[str, float]:
    """Host-side means for logging, over real (prompt, rollout) slots only, overall and per domain.

    Args:
      total: (B, G) from compute_rewards.
      components: its (B, G) components.
      inputs: the RewardInputs they were computed from (for the masks and domains).
      prefix: namespace of the keys.

    Returns:
      {f"{prefix}/total", f"{prefix}/<component>", f"{prefix}/<component>/<domain>" …}: format, type and
      grounding are averaged over live slots; distance, depth_gap, in_image, depth_ok, distance_ok and
      depth_gate_blocked (how often the gate takes away credit the distance alone would give) over the
      slots where a distance was measured (absent when none was); depth_gate_blocked_share over the slots
      the distance alone credits (absent if none). Domains with no live slot are left out.
    """
    live = np.asarray(inputs.valid, bool) & np.asarray(inputs.prompt_valid, bool)[:, None]  # (B, G)
    domain = np.broadcast_to(np.asarray(inputs.domain)[:, None], live.shape)
    measured = live & (np.asarray(components["measured"]) > 0)
    values = {
        "total": np.asarray(total),
        **{k: np.asarray(v) for k, v in components.items() if k != "measured"},
    }
    out: dict[str, float] = {f"{prefix}/measured_fraction": float(measured.sum() / max(live.sum(), 1))}
    groups = [("", np.ones_like(live))] + [(f"/{d.name.lower()}", domain == int(d)) for d in Domain]
    for suffix, sel in groups:
        for name, value in values.items():
            where = (measured if name in _PER_MEASUREMENT else live) & sel
            if where.any():
                out[f"{prefix}/{name}{suffix}"] = float(value[where].mean())
        near = values["distance_ok"][measured & sel] > 0
        if near.any():  # of the points the distance alone credits, the share the gate blocks
            blocked = values["depth_gate_blocked"][measured & sel] > 0
            out[f"{prefix}/depth_gate_blocked_share{suffix}"] = float(blocked[near].mean())
    return out


_PER_MEASUREMENT = frozenset(
    {"distance", "depth_gap", "in_image", "depth_ok", "distance_ok", "depth_gate_blocked"}
)
