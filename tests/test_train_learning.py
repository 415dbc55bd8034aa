"""GRPO learns a toy pointing task: the mean dense reward of the tiny policy rises within a few dozen steps.

Task: one image (a red square on grey) and the instruction "point to the red square". A random stand-in
never writes the answer format, so the response's single token IS the answer: token t names cell
t mod 16 of a 4×4 grid over the model-frame image, whose centre is the predicted point (then mapped back
to the original frame, as in the loop). Everything else is the real machinery: the KV-cache sampler (G rollouts
sharing a prefill), the dense distance-aware reward kernel, group advantages, and the micro-batched
update with the clipped objective, KL to the reference and AdamW.
"""

from __future__ import annotations

import numpy as np
import pytest
from flax import nnx

from navimaster_jax.actions import (
    Action,
    ActionType,
    Domain,
    ParsedResponse,
    ParseStatus,
)
from navimaster_jax.advantages import AdvantageConfig, compute_advantages
from navimaster_jax.models import load_pretrained
from navimaster_jax.models.sampling import Sampler, prepare_prompts
from navimaster_jax.models.scoring import score_inputs
from navimaster_jax.models.standin import write_standin
from navimaster_jax.models.tokenizer import PromptEncoder
from navimaster_jax.objective import ObjectiveConfig
from navimaster_jax.rewards import RewardConfig, RewardTarget, compute_rewards, encode_batch
from navimaster_jax.train.config import OptimConfig
from navimaster_jax.train.state import create_state, make_optimizer, trainable_mask
from navimaster_jax.train.update import UpdateBatch, Updater

pytestmark = pytest.mark.slow
G, T, GRID, STEPS = 16, 1, 4, 16


def decode_point(tokens: np.ndarray, size: tuple[int, int]) -> tuple[float, float]:
    w, h = size
    cell = int(tokens[0]) % (GRID * GRID)
    return ((cell % GRID + 0.5) * w / GRID, (cell // GRID + 0.5) * h / GRID)


def test_mean_dense_reward_rises(tmp_path):
    model, cfg = load_pretrained(write_standin(str(tmp_path / "m"), preset="tiny", seed=0))
    enc = PromptEncoder.from_pretrained(str(tmp_path / "m"), buckets=(64,))
    img = np.full((56, 84, 3), 128, np.uint8)
    img[10:24, 50:64] = (220, 30, 30)
    target = (57.0, 17.0)
    msgs = [
        {
            "role": "user",
            "content": [
                {"type": "image", "image": img},
                {"type": "text", "text": "Point to the red square."},
            ],
        }
    ]
    batch = enc([msgs])
    inputs = prepare_prompts(batch, cfg)
    cmap = batch.coords[0][0]
    graphdef, params = nnx.split(model)
    sampler = Sampler(graphdef, cfg, enc.eos_token_ids, enc.pad_token_id)
    mask = trainable_mask(params, "full")
    optim = OptimConfig(
        learning_rate=3e-2, schedule="constant", weight_decay=0.0
    )  # Adam and clipping as default
    tx, _ = make_optimizer(optim, mask, STEPS)
    updater = Updater(graphdef, tx, ObjectiveConfig(beta=0.0), mask)
    state = create_state(params, tx, seed=0)
    reward_cfg = RewardConfig(theta_d=25.0, theta_h=None)
    gt = RewardTarget(Action(ActionType.MOVETO, point=target), (84, 56), Domain.EMBODIED, None)
    model_size = (cmap.model_size[1], cmap.model_size[0])  # (W, H)

    means = []
    for step in range(STEPS):
        out = sampler.generate(
            state.params,
            inputs,
            group_size=G,
            max_new_tokens=T,
            temperature=1.0,
            seed=step,
            force_length=True,
        )
        parsed = [
            [
                ParsedResponse(
                    ParseStatus.OK,
                    Action(
                        ActionType.MOVETO,
                        point=tuple(cmap.to_original(decode_point(out.tokens[0, g], model_size))),
                    ),
                    "",
                    "",
                )
                for g in range(G)
            ]
        ]
        ri = encode_batch(parsed, [gt])
        total, _ = compute_rewards(ri, reward_cfg)
        rewards = np.asarray(total)
        means.append(float(rewards.mean()))
        adv = np.asarray(
            compute_advantages(rewards, np.ones_like(rewards, bool), ri.domain, AdvantageConfig())
        )
        b = UpdateBatch(
            score_inputs(inputs, out.tokens, out.mask), out.logprobs.reshape(G, T), None, adv.reshape(G)
        )
        m = out.mask
        state, metrics = updater.step(state, [b], np.array([m.sum(), G, T], np.float32))
        assert int(metrics["finite"]) == 1

    first, last = np.mean(means[:4]), np.mean(means[-4:])
    # λ1 + λ2 are always earned (format and type fixed by the decoding); only grounding R_G ∈ [0, 1] varies.
    assert last > first + 0.3, (first, last, means)
    assert updater.trace_counts["grad"] == 1 and sampler.trace_counts["decode"] == 1  # no retrace
