"""What answers a turn of online GRPO (train/online.py): the model policy or a scripted agent.

`PolicyTurns` is the model: the live episodes' samples → prompts (`encode_turn`: `data.prompts.policy_prompt`
and the policy's encoder, the oldest history steps dropped past the token budget) → ONE `Policy.generate` call
(group size 1), padded to a row bucket. With several processes (`mesh` given; the trainer gives it when
jax.process_count() > 1) each process builds and encodes only the prompts of the call's rows its devices hold
(`train.local_rows.generate`, as the offline rollout): the environments and the sampler's outputs stay whole
on every process, the prompts of the other processes' rows are None in its TurnOutput, and
`online.to_rollout_batch` builds the update's rows again the same way (reusing the prompts it built here).
`ScriptedTurns` answers without a model (the expert's advice, or any text function).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol

import numpy as np

from navimaster_jax.data import prompts
from navimaster_jax.data.samples import Sample, truncate_history
from navimaster_jax.models.tokenizer import EncodedPrompt
from navimaster_jax.train import local_rows

__all__ = ["PolicyTurns", "ScriptedTurns", "TurnOutput", "TurnPolicy", "encode_turn"]


def encode_turn(
    encoder: Any, sample: Sample, max_prompt_length: int | None
) -> tuple[EncodedPrompt, tuple[float, float]]:
    """A turn's prompt, encoded, and the (sx, sy) of the frame its answer lives in.

    Built as offline (`data.prompts.policy_prompt` + `encoder.encode`); a prompt longer than
    `max_prompt_length` tokens drops its oldest history steps (`data.samples.truncate_history`, as the
    offline pools do); None = no budget.

    Raises:
      ValueError: even without history the prompt exceeds the budget (names the budget and the sample).
    """
    messages, cmap = prompts.policy_prompt(sample, encoder.image_processor, encoder.prompt_style)
    encoded = encoder.encode(messages)
    budget = max_prompt_length
    if budget is None or len(encoded.input_ids) <= budget:
        return encoded, cmap.scale_xy
    hw = sample.image.shape[:2]
    build = functools.partial(prompts.build_messages, scale=cmap.scale_xy, style=encoder.prompt_style)
    fitted = truncate_history(sample, lambda m: encoder.count_tokens(m, [hw]), budget, build=build)
    if not isinstance(fitted, Sample):
        raise ValueError(f"max_prompt_length={budget}: {fitted.reason} ({sample.key})")
    messages, cmap = prompts.policy_prompt(fitted, encoder.image_processor, encoder.prompt_style)
    return encoder.encode(messages), cmap.scale_xy


class TurnOutput(NamedTuple):
    """One policy call's answers for N live episodes.

    Attributes:
      texts: (N) the responses.
      scale_xy: (N) (sx, sy) of the frame each answer's pixels live in (x_answer = sx · x_original).
      prompts: (N) the EncodedPrompt the sampler saw, or None (a policy without a model).
      tokens: (N, L) int32 response ids (pad after EOS), or None.
      logprobs: (N, L) float32 untempered sampler log-probs (0 where masked), or None.
      mask: (N, L) int32, 1 up to and including EOS, or None.
      timings: seconds of this call: prompt_s (build + encode), sample_s (the sampler).
    """

    texts: list[str]
    scale_xy: list[tuple[float, float]]
    prompts: list[EncodedPrompt] | None = None
    tokens: np.ndarray | None = None
    logprobs: np.ndarray | None = None
    mask: np.ndarray | None = None
    timings: dict[str, float] | None = None


class TurnPolicy(Protocol):
    """What answers one turn: N prompt-ready samples → TurnOutput of N answers, in order."""

    def __call__(self, samples: Sequence[Sample], seed: int, state: Any = None) -> TurnOutput: ...


class PolicyTurns:
    """The model policy as a TurnPolicy: ONE `Policy.generate` call (group size 1) per turn.

    Prompts are built as offline (`data.prompts.policy_prompt` + the policy's encoder), padded with copies of
    the last one (answers dropped) to the smallest of `row_buckets` that holds them: one batch shape per
    (row bucket, prompt bucket), whatever the number of live episodes.

    Args:
      policy: a `models.policy.Policy` (its encoder, `generate`).
      batch_size: prompts per sampler call (the group size G); more live samples than this make a bigger call.
      row_buckets: call sizes, ascending to batch_size; None = (batch_size,). The trainer's: multiples of G.
      max_new_tokens, temperature, top_p, greedy: sampling controls (`Policy.generate`).
      max_prompt_length: token budget; a longer prompt drops its oldest history steps
        (`data.samples.truncate_history`, as the offline pools do); None = no budget.
      chunk_prompts: `Policy.generate`'s chunk_prompts.
      mesh: the trainer's mesh to build per-process rows on (module docstring; every row bucket must then
        split over its data × fsdp shards); None = every prompt built here (one process).
    """

    def __init__(
        self,
        policy: Any,
        *,
        batch_size: int,
        max_new_tokens: int,
        temperature: float = 1.0,
        top_p: float = 1.0,
        greedy: bool = False,
        max_prompt_length: int | None = None,
        chunk_prompts: int | None = None,
        row_buckets: Sequence[int] | None = None,
        mesh: Any = None,
    ):
        if batch_size < 1 or max_new_tokens < 1:
            raise ValueError(
                f"PolicyTurns: batch_size and max_new_tokens must be ≥ 1, got {batch_size}, {max_new_tokens}"
            )
        self.row_buckets = b = tuple(row_buckets) if row_buckets is not None else (batch_size,)
        if not b or list(b) != sorted(set(b)) or b[0] < 1 or b[-1] != batch_size:
            raise ValueError(f"PolicyTurns: row_buckets must ascend from ≥ 1 to batch_size={batch_size}: {b}")
        self.policy, self.batch_size, self.max_new_tokens = policy, batch_size, max_new_tokens
        self.temperature, self.top_p, self.greedy = temperature, top_p, greedy
        self.max_prompt_length, self.chunk_prompts = max_prompt_length, chunk_prompts
        self.mesh, self.calls = mesh, 0
        if mesh is not None:
            for rows in b:  # the error names the buckets, before any turn runs
                local_rows.rows_by_process(mesh.devices, rows, "PolicyTurns row bucket")

    def encode(self, sample: Sample) -> tuple[EncodedPrompt, tuple[float, float]]:
        """`encode_turn` with this policy's encoder and token budget."""
        return encode_turn(self.policy.encoder, sample, self.max_prompt_length)

    def __call__(self, samples: Sequence[Sample], seed: int, state: Any = None) -> TurnOutput:
        if self.mesh is not None:
            return self._local(samples, seed, state)
        t0 = time.perf_counter()
        built = [self.encode(s) for s in samples]
        encoded = [e for e, _ in built]
        n = len(encoded)
        rows = self._rows(n)
        padded = encoded + [encoded[-1]] * (rows - n)
        local_rows.log_sample_ids(list(samples) + [samples[-1]] * (rows - n), range(rows), "turn")
        t1 = time.perf_counter()
        gen = self.policy.generate(prompts=padded, state=state, seed=seed, **self._sampling())
        self.calls += 1
        timings = {"prompt_s": t1 - t0, "sample_s": time.perf_counter() - t1}
        texts = [gen.texts[i][0] for i in range(n)]
        scales = [s for _, s in built]
        return TurnOutput(
            texts, scales, encoded, gen.tokens[:n, 0], gen.logprobs[:n, 0], gen.mask[:n, 0], timings
        )

    def _sampling(self) -> dict[str, Any]:
        """The sampler's keyword arguments of every turn call (one response per prompt)."""
        return dict(
            group_size=1, max_new_tokens=self.max_new_tokens, temperature=self.temperature, top_p=self.top_p,
            greedy=self.greedy, chunk_prompts=self.chunk_prompts,
        )  # fmt: skip

    def _rows(self, n: int) -> int:
        return next((b for b in self.row_buckets if b >= n), n)

    def _local(self, samples: Sequence[Sample], seed: int, state: Any) -> TurnOutput:
        """__call__ with per-process rows: this process encodes the prompts of its own rows only."""
        n, built, spent = len(samples), {}, [0.0]
        padded = list(samples) + [samples[-1]] * (self._rows(n) - n)

        def encode(i: int, sample: Sample) -> EncodedPrompt:
            t = time.perf_counter()
            built[i] = self.encode(sample)[0]
            spent[0] += time.perf_counter() - t
            return built[i]

        t0 = time.perf_counter()
        gen = local_rows.generate(
            self.policy,
            padded,
            self.mesh,
            state=state,
            seed=seed,
            encode=encode,
            kind="turn",
            **self._sampling(),
        )
        self.calls += 1
        timings = {"prompt_s": spent[0], "sample_s": time.perf_counter() - t0 - spent[0]}
        scales = [gen.coords[i][0].scale_xy for i in range(n)]  # the maps local_rows.generate computed
        return TurnOutput(
            [gen.texts[i][0] for i in range(n)], scales, [built.get(i) for i in range(n)],
            gen.tokens[:n, 0], gen.logprobs[:n, 0], gen.mask[:n, 0], timings,
        )  # fmt: skip


class ScriptedTurns:
    """A TurnPolicy without a model: `respond(sample) -> text`, answering in ORIGINAL pixels (scale 1).

    `ScriptedTurns.expert()` answers the expert's advice (`sample.action`): the ceiling of a group's return.
    No tokens: its groups can be scored and measured, not trained on.
    """

    def __init__(self, respond: Callable[[Sample], str]):
        self.respond = respond
        self.calls = 0

    @classmethod
    def expert(cls) -> ScriptedTurns:
        """Answers `sample.action`, the expert's advice from the reached state, in the prompts' format."""
        return cls(lambda s: f"<think>expert</think><answer>{s.action.to_answer()}</answer>")

    def __call__(self, samples: Sequence[Sample], seed: int, state: Any = None) -> TurnOutput:
        del seed, state
        t0 = time.perf_counter()
        texts = [self.respond(s) for s in samples]
        self.calls += 1
        return TurnOutput(texts, [(1.0, 1.0)] * len(texts), timings={"sample_s": time.perf_counter() - t0})
