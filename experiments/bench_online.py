r"""Online rollouts: one sampler call per turn for all B groups (`run_many`) vs one call per group (`run`).

  python experiments/bench_online.py --json=runs/bench/bench_online.json [--steps=3]

Setting: `configs/online_standin.py` (default preset: B = 4 groups × G = 5 episodes, half GUI phone tasks,
half ObjectNav, up to 10 turns, 32 new tokens, the shipped base). Each rollout step draws its B tasks with
the trainer's own `draw_group_task` and runs them twice, in the same process with the same params:

  joint        `OnlineRolloutEngine.run_many` over the B groups (the trainer's path): every turn ONE sampler
               call answers the live episodes of all groups, padded to the next multiple of G (row buckets);
  joint_fixed  the same, always padded to B·G prompts (the trainer before 2026-12-25);
  per_group    `OnlineRolloutEngine.run` group after group, its sampler padded to G prompts (an engine built
               for one group per rollout, so it does not pay for B·G rows).

The modes alternate step by step after one untimed step each (compiles). Sampling noise follows a row's
place in the call, so the two modes take different turns; the figure of merit is wall seconds per episode
turn (a live environment's policy answer + step), summed over the step's groups. Also reported: each mode's
per-turn split (prompt building, sampler, environment step, expert replanning, parsing, reward) from the
engine's own timers, and the environment's share of a turn (issue #16's "must not dominate").
"""

from __future__ import annotations

import os
import resource
import statistics
import time

from absl import app, flags
from bench_common import print_and_write  # experiments/bench_common.py, beside this file

_STEPS = flags.DEFINE_integer("steps", 3, "Timed rollout steps per mode (after one untimed step each).")
_JSON = flags.DEFINE_string("json", None, "Write the flat result object here.")
_HERE = os.path.dirname(os.path.abspath(__file__))
PHASES = ("prompt_s", "sample_s", "env_s", "expert_s", "parse_s", "reward_s")


def _config(groups: int | None = None):
    import importlib.util

    from navimaster_jax.train.config import validate

    spec = importlib.util.spec_from_file_location(
        "online_cfg", os.path.join(_HERE, "..", "configs", "online_standin.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    c = mod.get_config("")
    c.online.filmstrip_every_steps = None
    if groups is not None:
        c.online.groups_per_rollout = groups
    return validate(c)


def main(argv):
    del argv
    import jax.numpy as jnp

    from navimaster_jax.models.policy import Policy
    from navimaster_jax.train.online_loop import OnlineRollouts, draw_group_task, group_sampler_seed

    cfg, one = _config(), _config(groups=1)
    policy = Policy.from_pretrained(cfg.model_path, jnp.float32, buckets=cfg.data.prompt_buckets)
    joint = OnlineRollouts(policy, cfg, 20, None)  # the trainer's: one call, padded to a multiple of G
    fixed = OnlineRollouts(policy, cfg, 20, None)  # the same, always padded to B·G rows (before 2026-12-25)
    fixed.engine.turns.row_buckets = (fixed.engine.turns.batch_size,)
    single = OnlineRollouts(policy, one, 20, None)  # a sampler call of G rows
    b_n = cfg.online.groups_per_rollout

    def step(mode: str, r: int) -> dict:
        tasks = [draw_group_task(cfg, r, b, scenes=joint.scenes, sim=joint._sim) for b in range(b_n)]
        seed = group_sampler_seed(
            1000 + r, 0
        )  # per_group: group b draws from group_sampler_seed(1000 + r, b)
        t0 = time.perf_counter()
        if mode in ("joint", "joint_fixed"):
            ro = joint if mode == "joint" else fixed
            specs = [(ro.batch(g, b), g.task, g.seed, "online") for b, g in enumerate(tasks)]
            groups = ro.engine.run_many(specs, sampler_seed=seed, state=policy.state)
        else:
            groups = [
                single.engine.run(
                    single.batch(g, 0), g.task, g.seed, sampler_seed=seed + b, state=policy.state
                )
                for b, g in enumerate(tasks)
            ]
        wall = time.perf_counter() - t0
        turns = sum(int(ro.lengths.sum()) for ro in groups)
        tm = {k: sum(ro.timings.get(k, 0.0) for ro in groups) for k in PHASES}
        return {"wall_s": wall, "turns": turns, **tm}

    rows: dict[str, list[dict]] = {"joint": [], "joint_fixed": [], "per_group": []}
    for r in range(_STEPS.value + 1):
        for mode in rows:
            res = step(mode, r)
            print(
                f"rollout step {r} {mode:9s} {res['wall_s']:6.2f} s, {res['turns']} episode turns", flush=True
            )
            if r > 0:
                rows[mode].append(res)
    out: dict[str, float | int] = {"groups": b_n, "group_size": cfg.online.group_size, "steps": _STEPS.value}
    for mode, rs in rows.items():
        turns = sum(x["turns"] for x in rs)
        out[f"{mode}_s_per_step"] = statistics.median(x["wall_s"] for x in rs)
        out[f"{mode}_turns_per_step"] = turns / len(rs)
        out[f"{mode}_ms_per_turn"] = 1000 * sum(x["wall_s"] for x in rs) / max(turns, 1)
        for k in PHASES:
            out[f"{mode}_{k[:-2]}_ms_per_turn"] = 1000 * sum(x[k] for x in rs) / max(turns, 1)
        env = sum(x["env_s"] for x in rs)
        out[f"{mode}_env_share"] = env / max(sum(x["wall_s"] for x in rs), 1e-9)
    out["speedup_joint_per_turn"] = out["per_group_ms_per_turn"] / out["joint_ms_per_turn"]
    out["speedup_joint_vs_fixed_per_turn"] = out["joint_fixed_ms_per_turn"] / out["joint_ms_per_turn"]
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print_and_write(out, _JSON.value)


if __name__ == "__main__":
    app.run(main)
