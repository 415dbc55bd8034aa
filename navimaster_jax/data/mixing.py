"""Domain mixing, staged schedules and distribution-preserving subsampling, as a resumable iterator.

The paper trains on N = 20k samples, 10k GUI + 10k embodied (5:5), for 3 epochs, mixed in one stage; its
ablations change the ratio at the same N (0:10, 1:9, 3:7) and try two stages (GUI then embodied and the
reverse, appendix E "Data Usage"). Subsets keep the source's action-type distribution (appendix E
"Sampling strategy"): `stratified_subsample` allocates n over the strata by largest remainder, so every
stratum gets ⌊n·p⌋ or ⌈n·p⌉ items, then draws uniformly inside each stratum.

`DataMixer` fixes the selected set once (seeded), then walks a schedule of stages × epochs; each epoch is a
permutation drawn from (seed, stage, epoch), so the whole sequence is a pure function of the config and
a position integer. `state_dict()` / `load_state_dict()` save and restore that position (with a
fingerprint of the config, so a resumed run cannot silently continue a different sequence).
"""

from __future__ import annotations

import collections
import zlib
from collections.abc import Callable, Hashable, Iterator, Mapping, Sequence
from typing import Any, Generic, TypeVar

import numpy as np

T = TypeVar("T")

#: The paper's GUI:embodied ratios (main run and ablation).
PAPER_RATIOS = {"5:5": (5, 5), "0:10": (0, 10), "1:9": (1, 9), "3:7": (3, 7)}
#: config.data.stages → the DataMixer's stage schedule (appendix E "Data Usage"); None = one mixed stage.
STAGES: dict[str, list[list[str]] | None] = {
    "mix": None,
    "gui_then_embodied": [["gui"], ["embodied"]],
    "embodied_then_gui": [["embodied"], ["gui"]],
}


def action_type_key(item: Any) -> Hashable:
    """Default stratum of a sample / step: (domain, action type) where the item has them."""
    domain = getattr(item, "domain", None)
    return (None if domain is None else int(domain), int(item.action.type))


def allocate(counts: Sequence[int], n: int) -> list[int]:
    """Splits n over strata proportionally to `counts` by largest remainder (Hamilton's method).

    Args:
      counts: stratum sizes.
      n: total to allocate, 0 <= n <= sum(counts).
    Returns:
      Per-stratum allocations summing to n, each within 1 of n·count/sum and never above its count.
    """
    total = sum(counts)
    if not 0 <= n <= total:
        raise ValueError(f"cannot take {n} items from {total}")
    if n == 0:
        return [0] * len(counts)
    quotas = [n * c / total for c in counts]
    alloc = [int(q) for q in quotas]
    # Ties broken by stratum order so the result is deterministic.
    order = sorted(range(len(counts)), key=lambda i: (-(quotas[i] - alloc[i]), i))
    for i in order[: n - sum(alloc)]:
        alloc[i] += 1
    return alloc


def stratified_subsample(
    items: Sequence[T], n: int, *, seed: int, key: Callable[[T], Hashable] | None = action_type_key
) -> list[int]:
    """Indices of n items whose stratum distribution matches the whole set's (see `allocate`).

    Args:
      items: the pool.
      n: how many to keep.
      seed: randomness of the draw inside each stratum.
      key: stratum of an item; None draws uniformly over the whole pool.
    Returns:
      Sorted indices into `items`.
    """
    rng = np.random.default_rng([seed, 0x5AB])
    if key is None:
        if not 0 <= n <= len(items):
            raise ValueError(f"cannot take {n} items from {len(items)}")
        return sorted(rng.choice(len(items), size=n, replace=False).tolist())
    strata: dict[Hashable, list[int]] = collections.defaultdict(list)
    for i, it in enumerate(items):
        strata[key(it)].append(i)
    groups = sorted(strata.values(), key=lambda g: g[0])  # order of first appearance: deterministic
    picked: list[int] = []
    for g, k in zip(groups, allocate([len(g) for g in groups], n)):
        picked.extend(np.asarray(g)[rng.choice(len(g), size=k, replace=False)].tolist())
    return sorted(picked)


def _name_seed(name: str) -> int:
    return zlib.crc32(name.encode())  # stable across processes, unlike hash()


class DataMixer(Generic[T]):
    """A deterministic, resumable stream over several named pools (e.g. "gui", "embodied").

    Args:
      pools: name → items (Samples, or anything `key` understands).
      ratios: name → weight, e.g. {"gui": 5, "embodied": 5}; pools with weight 0 are left out.
      total: size N of the selected set; each pool contributes N·w/Σw (largest remainder), drawn with
        `stratified_subsample`. None → the largest N the pools can supply at these ratios (a pool at its
        full size is kept whole).
      stages: the schedule; each stage is a list of pool names trained together. None → one mixed stage of
        every pool ("mix"); [["gui"], ["embodied"]] is the paper's GUI-then-embodied schedule.
      epochs: passes over each stage's items (the paper: 3).
      seed: every randomness derives from it.
      key: stratum function for the subsampling (None: uniform).
    """

    def __init__(
        self,
        pools: Mapping[str, Sequence[T]],
        ratios: Mapping[str, float],
        *,
        total: int | None = None,
        stages: Sequence[Sequence[str]] | None = None,
        epochs: int = 1,
        seed: int = 0,
        key: Callable[[T], Hashable] | None = action_type_key,
    ):
        if set(ratios) - set(pools):
            raise ValueError(
                f"ratios name unknown pools {sorted(set(ratios) - set(pools))}; pools: {sorted(pools)}"
            )
        if any(w < 0 for w in ratios.values()) or sum(ratios.values()) <= 0:
            raise ValueError(f"ratios must be >= 0 with a positive sum, got {dict(ratios)}")
        if epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {epochs}")
        active = [p for p in pools if ratios.get(p, 0) > 0]
        wsum = sum(ratios[p] for p in active)
        if total is None:
            total = int(min(len(pools[p]) * wsum / ratios[p] + 1e-9 for p in active))
        counts = dict(zip(active, allocate([round(ratios[p] * 1e6) for p in active], total)))
        for p, c in counts.items():
            if c > len(pools[p]):
                raise ValueError(
                    f"pool {p!r} has {len(pools[p])} items, the ratio asks for {c} of total={total}"
                )
        stages = [list(active)] if stages is None else [list(s) for s in stages]
        for s in stages:
            if not s or set(s) - set(active):
                raise ValueError(f"stage {s} must name active pools (non-zero ratio): {active}")
        self.pools = pools
        self.seed, self.epochs = int(seed), int(epochs)
        self.selected = {
            p: stratified_subsample(pools[p], counts[p], seed=self.seed + _name_seed(p), key=key)
            for p in active
        }
        # Per stage: a flat table of (pool, index) the epoch permutations index into.
        self._stage_items = [[(p, i) for p in s for i in self.selected[p]] for s in stages]
        self.stages = stages
        self._fingerprint = zlib.crc32(
            repr(
                (
                    self.seed,
                    self.epochs,
                    stages,
                    sorted(counts.items()),
                    {p: len(v) for p, v in pools.items()},
                )
            ).encode()
        )
        self.position = 0
        self._perm_cache: tuple[tuple[int, int], np.ndarray] | None = None

    def __len__(self) -> int:
        """Items in the whole schedule (Σ over stages of epochs × stage size)."""
        return sum(self.epochs * len(s) for s in self._stage_items)

    def locate(self, position: int) -> tuple[int, int, int]:
        """(stage, epoch, offset within the epoch) of a stream position."""
        if not 0 <= position < len(self):
            raise IndexError(f"position {position} outside the schedule of {len(self)} items")
        for stage, items in enumerate(self._stage_items):
            span = self.epochs * len(items)
            if position < span:
                return stage, position // len(items), position % len(items)
            position -= span
        raise AssertionError("unreachable")

    def _permutation(self, stage: int, epoch: int) -> np.ndarray:
        if self._perm_cache is None or self._perm_cache[0] != (stage, epoch):
            rng = np.random.default_rng([self.seed, 0xE90C, stage, epoch])
            self._perm_cache = ((stage, epoch), rng.permutation(len(self._stage_items[stage])))
        return self._perm_cache[1]

    def index_at(self, position: int) -> tuple[str, int]:
        """(pool name, index into that pool) of the item at a stream position."""
        stage, epoch, offset = self.locate(position)
        return self._stage_items[stage][int(self._permutation(stage, epoch)[offset])]

    def __iter__(self) -> Iterator[T]:
        return self

    def __next__(self) -> T:
        if self.position >= len(self):
            raise StopIteration
        pool, i = self.index_at(self.position)
        self.position += 1
        return self.pools[pool][i]

    def state_dict(self) -> dict[str, int]:
        """The resumable state: the stream position and a fingerprint of the configuration."""
        return {"position": self.position, "fingerprint": self._fingerprint}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Continues the exact sequence from a saved state (same pools, ratios, seed, schedule required)."""
        if state.get("fingerprint") != self._fingerprint:
            raise ValueError(
                f"mixer state fingerprint {state.get('fingerprint')} does not match this configuration "
                f"({self._fingerprint}): pools, ratios, total, stages, epochs or seed changed"
            )
        pos = int(state["position"])
        if not 0 <= pos <= len(self):
            raise ValueError(f"mixer state position {pos} outside [0, {len(self)}]")
        self.position = pos
