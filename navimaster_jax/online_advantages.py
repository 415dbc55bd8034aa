"""Advantages of online multi-turn GRPO (issue #16): one task, G episodes, T turns each.

Inputs are fixed-shape (G, T) arrays (or (B, G, T): B groups, vmapped): step rewards r, the mask m of the
turns taken (live and valid), and integer state ids s (equal id = identical environment state; map
hashable keys with `state_ids_from_keys`). Masked turns get advantage 0. Modes (`OnlineAdvantageConfig`):

  episode: GRPO over the episodes' returns R_i = Σ_t m_it r_it: A_it = (R_i − mean R)/(std R + ε) over the
           episodes with a turn, broadcast to every turn of episode i;
  step:    GRPO within each turn index: A_it = (r_it − mean_j r_jt)/(std_j r_jt + ε) over the episodes j
           still live at turn t;
  gigpo:   GiGPO (verl-agent, arXiv 2505.10978): A = A^E + ω·A^S, A^E the episode mode, and A^S the
           normalised discounted return within anchor groups: every valid step (i, t) of the group whose
           state id is identical, with G_it = Σ_{k ≥ t} γ^(k−t) m_ik r_ik its discounted return from that
           step (masked turns add nothing); a singleton anchor group has A^S = 0.

Credit beyond the turns taken (`credit`, optional, (G, T) bool ⊇ mask): the returns sum r over the credited
turns instead of the taken ones (R_i = Σ_t c_it r_it, G_it = Σ_{k ≥ t} γ^(k−t) c_ik r_ik), and the step mode's
group at turn index t holds the episodes credited there; advantages still go to the taken turns only, and
anchor groups hold taken turns only. The trainer credits a successful episode's untaken turns with the best
reward a turn can earn (`train.online_rewards.turn_advantages`: the goal as an absorbing state), so a return
can never grow by putting the goal off, and in the step mode an episode still going at turn t is compared
with the ones already at the goal.

Every normalisation follows advantages.py's `group_advantages`: std with `std_ddof` (1 = Bessel, as
torch.std), ε added to it, `scale="none"` for Dr. GRPO's plain centring, and a group with fewer than 2
members or all values equal gets exactly 0 (equality tested on the values, not on a float mean). The
episode and step modes call it directly (one group of episodes; one group per turn index); GiGPO's anchor
groups are sets of equal state id rather than an axis, so their normalisation is written over an
id-equality matrix (`_grouped`), checked against `advantages.group_advantages` where the two coincide.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from collections.abc import Callable, Hashable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from navimaster_jax.advantages import group_advantages
from navimaster_jax.schema import is_finite_number

__all__ = [
    "ONLINE_ADVANTAGE_FNS",
    "TRACE_COUNTS",
    "OnlineAdvantageConfig",
    "anchor_advantages",
    "compute_online_advantages",
    "discounted_returns",
    "episode_advantages",
    "gigpo_advantages",
    "state_ids_from_keys",
    "step_advantages",
]

#: Incremented each time the kernel is traced.
TRACE_COUNTS: collections.Counter[str] = collections.Counter()
_SCALES = ("std", "none")


@dataclasses.dataclass(frozen=True, kw_only=True)
class OnlineAdvantageConfig:
    """How an online group's step rewards become per-turn advantages.

    Attributes:
      mode: a key of ONLINE_ADVANTAGE_FNS: "episode", "step" or "gigpo" (module docstring).
      eps: ε added to every std (1e-6, as advantages.AdvantageConfig).
      std_ddof: delta degrees of freedom of every std: 1 = Bessel (torch.std), 0 = population.
      scale: "std" (GRPO) or "none" (Dr. GRPO: centre only).
      gamma: γ ∈ [0, 1], the discount of GiGPO's step returns (0.95 in the GiGPO paper).
      omega: ω ≥ 0, the weight of GiGPO's step-level advantage A^S (1 in the GiGPO paper).
    """

    mode: str = "episode"
    eps: float = 1e-6
    std_ddof: int = 1
    scale: str = "std"
    gamma: float = 0.95
    omega: float = 1.0

    def __post_init__(self):
        if self.mode not in ONLINE_ADVANTAGE_FNS:
            raise ValueError(
                f"OnlineAdvantageConfig.mode={self.mode!r} is unknown; known modes: {sorted(ONLINE_ADVANTAGE_FNS)}"
            )
        if not (is_finite_number(self.eps) and self.eps >= 0):
            raise ValueError(f"OnlineAdvantageConfig.eps must be finite and ≥ 0, got {self.eps!r}")
        if isinstance(self.std_ddof, bool) or self.std_ddof not in (0, 1):
            raise ValueError(f"OnlineAdvantageConfig.std_ddof must be 0 or 1, got {self.std_ddof!r}")
        if self.scale not in _SCALES:
            raise ValueError(f"OnlineAdvantageConfig.scale must be one of {_SCALES}, got {self.scale!r}")
        if not (is_finite_number(self.gamma) and 0 <= self.gamma <= 1):
            raise ValueError(f"OnlineAdvantageConfig.gamma must be in [0, 1], got {self.gamma!r}")
        if not (is_finite_number(self.omega) and self.omega >= 0):
            raise ValueError(f"OnlineAdvantageConfig.omega must be finite and ≥ 0, got {self.omega!r}")


def _grouped(values, mask, ids, eps, ddof, scale):
    """(v − mean) / (std + ε) within the groups of equal id among the valid entries; shapes (N,)."""
    values = jnp.where(mask, values, 0.0)  # a masked entry may hold inf / nan: keep it out of the sums
    same = (ids[:, None] == ids[None, :]) & mask[:, None] & mask[None, :]  # (N, N)
    sf = same.astype(jnp.float32)
    n = sf.sum(-1)  # (N,) members of each entry's group
    mean = (sf @ values) / jnp.maximum(n, 1.0)
    dev = jnp.where(mask, values - mean, 0.0)
    var = (sf * jnp.square(values[None, :] - mean[:, None])).sum(-1) / jnp.maximum(n - ddof, 1.0)
    hi = jnp.where(same, values[None, :], -jnp.inf).max(-1)
    lo = jnp.where(same, values[None, :], jnp.inf).min(-1)
    spread = mask & (n >= 2) & (hi > lo)
    if scale == "none":
        return jnp.where(spread, dev, 0.0)
    return jnp.where(spread, dev / (jnp.sqrt(var) + eps), 0.0)


def _credited(mask, credit):
    m = jnp.asarray(mask, bool)
    return m, (m if credit is None else m | jnp.asarray(credit, bool))


def episode_advantages(rewards, mask, eps, ddof: int, scale: str = "std", credit=None) -> jax.Array:
    """A^E: GRPO over the G episodes' returns Σ_t c r (c = credit, default the mask), broadcast to their
    valid turns.

    Args:
      rewards: (G, T) step rewards.
      mask: (G, T) bool, the turns taken.
      eps: ε added to the std.
      ddof: 0 or 1 (static).
      scale: "std" or "none" (static).
      credit: (G, T) bool or None: the turns whose reward the return sums (module docstring).

    Returns:
      (G, T) float32; 0 at masked turns.
    """
    r = jnp.asarray(rewards, jnp.float32)
    m, c = _credited(mask, credit)
    ret = jnp.where(c, r, 0.0).sum(-1)  # (G,)
    a = group_advantages(ret[None], m.any(-1)[None], eps, ddof, scale)[0]  # (G,): one group of episodes
    return jnp.where(m, a[:, None], 0.0)


def step_advantages(rewards, mask, eps, ddof: int, scale: str = "std", credit=None) -> jax.Array:
    """GRPO over the rewards of each turn index t, among the episodes that took (or are credited) turn t.

    Args: as `episode_advantages`.

    Returns:
      (G, T) float32; 0 at masked turns.
    """
    r = jnp.asarray(rewards, jnp.float32)
    m, c = _credited(mask, credit)
    return jnp.where(m, group_advantages(r.T, c.T, eps, ddof, scale).T, 0.0)  # one group per turn index


def discounted_returns(rewards, mask, gamma, credit=None) -> jax.Array:
    """G_it = Σ_{k ≥ t} γ^(k−t) c_ik r_ik at valid turns (c = credit, default the mask), 0 at masked ones.
    (G, T) float32."""
    r = jnp.asarray(rewards, jnp.float32)
    m, c = _credited(mask, credit)
    k = jnp.arange(r.shape[-1])
    lag = k[None, :] - k[:, None]  # (T, T): [t, k] = k − t
    disc = jnp.where(lag >= 0, jnp.power(jnp.float32(gamma), jnp.maximum(lag, 0)), 0.0)  # γ^0 = 1, also γ = 0
    return jnp.where(m, jnp.where(c, r, 0.0) @ disc.T, 0.0)


def anchor_advantages(
    rewards, mask, state_ids, eps, ddof: int, scale: str = "std", gamma=0.95, credit=None
) -> jax.Array:
    """A^S: each valid step's discounted return, normalised within its anchor group (equal state id).

    Args:
      rewards, mask: (G, T) as `episode_advantages`.
      state_ids: (G, T) int state ids (read at valid turns only).
      eps, ddof, scale: as `episode_advantages`.
      gamma: γ of the returns.
      credit: as `episode_advantages` (the returns only; anchor groups hold taken turns).

    Returns:
      (G, T) float32; 0 at masked turns and in singleton anchor groups.
    """
    m = jnp.asarray(mask, bool)
    ret = discounted_returns(rewards, m, gamma, credit)
    ids = jnp.asarray(state_ids, jnp.int32)
    return _grouped(ret.reshape(-1), m.reshape(-1), ids.reshape(-1), eps, ddof, scale).reshape(ret.shape)


def gigpo_advantages(
    rewards, mask, state_ids, eps, ddof: int, scale: str = "std", gamma=0.95, omega=1.0, credit=None
) -> jax.Array:
    """GiGPO: A = A^E + ω·A^S (module docstring). (G, T) float32, 0 at masked turns."""
    a_e = episode_advantages(rewards, mask, eps, ddof, scale, credit)
    return a_e + omega * anchor_advantages(rewards, mask, state_ids, eps, ddof, scale, gamma, credit)


def _episode_mode(r, m, c, ids, eps, gamma, omega, ddof, scale):
    del ids, gamma, omega
    return episode_advantages(r, m, eps, ddof, scale, c)


def _step_mode(r, m, c, ids, eps, gamma, omega, ddof, scale):
    del ids, gamma, omega
    return step_advantages(r, m, eps, ddof, scale, c)


def _gigpo_mode(r, m, c, ids, eps, gamma, omega, ddof, scale):
    return gigpo_advantages(r, m, ids, eps, ddof, scale, gamma, omega, c)


ONLINE_ADVANTAGE_FNS: dict[str, Callable[..., jax.Array]] = {
    "episode": _episode_mode,
    "step": _step_mode,
    "gigpo": _gigpo_mode,
}


@functools.partial(jax.jit, static_argnames=("mode", "ddof", "scale"))
def _online_jit(rewards, mask, credit, ids, eps, gamma, omega, mode, ddof, scale):
    TRACE_COUNTS["compute_online_advantages"] += 1
    fn = functools.partial(ONLINE_ADVANTAGE_FNS[mode], ddof=ddof, scale=scale)
    if rewards.ndim == 3:  # (B, G, T): one group per leading index
        fn = jax.vmap(fn, in_axes=(0, 0, 0, 0, None, None, None))
    return fn(rewards, mask, credit, ids, eps, gamma, omega)


def compute_online_advantages(
    rewards: np.ndarray | jax.Array,
    mask: np.ndarray | jax.Array,
    state_ids: np.ndarray | jax.Array | None,
    config: OnlineAdvantageConfig,
    credit: np.ndarray | jax.Array | None = None,
) -> jax.Array:
    """Per-turn advantages of one group (G, T) or of B groups (B, G, T), after host-side checks.

    Args:
      rewards: (G, T) or (B, G, T) step rewards.
      mask: the same shape, bool: the turns taken.
      state_ids: the same shape, integer state ids (≥ 0 at valid turns); needed by mode "gigpo", may be
        None otherwise.
      config: OnlineAdvantageConfig.
      credit: None (the mask) or bool of the same shape: the turns whose rewards the returns sum (module
        docstring); the mask's turns are always credited.

    Returns:
      float32 advantages of the rewards' shape; 0 at masked turns.

    Raises:
      ValueError: a shape disagrees, state ids are missing (gigpo), not integers or negative at a valid
        turn, or a credited reward is not finite (the message names the first index).
    """
    if not isinstance(config, OnlineAdvantageConfig):
        raise ValueError(f"config must be an OnlineAdvantageConfig, got {type(config).__name__}")
    r = np.asarray(rewards, np.float32)
    m = np.asarray(mask)
    if r.ndim not in (2, 3):
        raise ValueError(f"rewards must be (G, T) or (B, G, T), got shape {r.shape}")
    if m.shape != r.shape or m.dtype != bool:
        raise ValueError(f"mask must be bool of the rewards' shape {r.shape}, got {m.dtype} {m.shape}")
    if state_ids is None:
        if config.mode == "gigpo":
            raise ValueError("state_ids are required for advantage mode 'gigpo' (state_ids_from_keys)")
        ids = np.zeros(r.shape, np.int32)
    else:
        ids = np.asarray(state_ids)
        if ids.shape != r.shape or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(
                f"state_ids must be integers of the rewards' shape {r.shape}, got {ids.dtype} {ids.shape}"
            )
        neg = m & (ids < 0)
        if neg.any():
            at = tuple(int(x) for x in np.argwhere(neg)[0])
            raise ValueError(f"state_ids{list(at)} = {int(ids[at])} < 0 at a valid turn")
        ids = ids.astype(np.int32)
    c = m if credit is None else np.asarray(credit)
    if c.shape != r.shape or c.dtype != bool:
        raise ValueError(
            f"credit must be None or bool of the rewards' shape {r.shape}, got {c.dtype} {c.shape}"
        )
    c = c | m
    bad = c & ~np.isfinite(r)
    if bad.any():
        at = tuple(int(x) for x in np.argwhere(bad)[0])
        raise ValueError(
            f"non-finite reward {float(r[at])} at rewards{list(at)} (…, episode, turn); {int(bad.sum())} in all"
        )
    return _online_jit(
        r, m, c, ids, np.float32(config.eps), np.float32(config.gamma), np.float32(config.omega),
        mode=config.mode, ddof=config.std_ddof, scale=config.scale,
    )  # fmt: skip


def state_ids_from_keys(keys: Sequence[Sequence[Hashable]], num_turns: int | None = None) -> np.ndarray:
    """Maps each episode's per-turn state keys to int ids, equal keys → equal ids (host side).

    Args:
      keys: (G) lists of hashable state keys (`EnvBatch.state_keys`), episode g's turn t at keys[g][t].
      num_turns: T, the padded length (default: the longest episode).

    Returns:
      (G, T) int32 ids numbered in order of first appearance (row-major), −1 past each episode's end.

    Raises:
      ValueError: an episode is longer than `num_turns`; TypeError: a key is not hashable (named).
    """
    rows = [list(r) for r in keys]
    t_max = max((len(r) for r in rows), default=0) if num_turns is None else num_turns
    ids = np.full((len(rows), t_max), -1, np.int32)
    table: dict[Hashable, int] = {}
    for g, row in enumerate(rows):
        if len(row) > t_max:
            raise ValueError(f"keys[{g}] has {len(row)} turns > num_turns={t_max}")
        for t, k in enumerate(row):
            try:
                ids[g, t] = table.setdefault(k, len(table))
            except TypeError:
                raise TypeError(f"keys[{g}][{t}] ({type(k).__name__}) is not hashable") from None
    return ids
