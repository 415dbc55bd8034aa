"""The `Agent` protocol every evaluator drives, the reference agents, and the model-policy agent.

An evaluator asks an agent for one decision per `Query` (a prompt-ready `Sample` plus a record id) and
gets back one `Response`: the raw text and the scale of the frame it answered in. The evaluator — never
the agent — parses the text (`actions.parse_response`) and maps its points back to the ORIGINAL frame
(DESIGN.md "one coordinate frame") before any metric. So a reference agent and the Qwen2.5-VL policy
plug in the same way, and a malformed answer is scored (zero) instead of crashing the run.

Reference agents, to show that the metrics discriminate:
  * `RandomAgent`: a uniformly random action type of the prompt's vocabulary with uniform random
    points (seeded, deterministic per record id);
  * `CentreAgent`: always the image centre (click for GUI prompts, moveto for embodied ones);
  * `OracleAgent`: answers `sample.action`, the ground truth (step-wise suites) or the oracle's action
    that the closed-loop runner puts there (the GUI expert, Algorithm 1's plan for ObjectNav).
They answer in original pixels, i.e. `scale_xy = (1, 1)`.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from navimaster_jax.actions import Action, ActionType, Direction
from navimaster_jax.data import prompts
from navimaster_jax.data.samples import Sample

__all__ = [
    "REFERENCE_AGENTS",
    "Agent",
    "CentreAgent",
    "OracleAgent",
    "PolicyAgent",
    "Query",
    "RandomAgent",
    "Response",
    "format_response",
    "make_agent",
]


@dataclasses.dataclass
class Query:
    """One decision asked of an agent.

    Attributes:
      record_id: the unique id predictions are keyed by (never a position in a list).
      sample: the prompt inputs (instruction, history, observation, task kind, source); `sample.action`
        is the ground truth (step-wise) or the oracle's action (closed loop). Only the oracle reads it.
      info: simulator state for scripted / diagnostic agents (ObjectNav: {"pose": Pose}); never shown to
        the model.
    """

    record_id: str
    sample: Sample
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


class Response(NamedTuple):
    """An agent's answer.

    Attributes:
      text: the raw response (`<think>…</think><answer>[…]</answer>` when well formed).
      scale_xy: (sx, sy) of the frame the answer's pixels live in: x_answer = sx · x_original.
    """

    text: str
    scale_xy: tuple[float, float] = (1.0, 1.0)


@runtime_checkable
class Agent(Protocol):
    """Anything that answers a batch of queries, one Response each, in order."""

    name: str

    def act(self, queries: Sequence[Query]) -> list[Response]: ...


def format_response(action: Action, thought: str = "") -> str:
    """The canonical response text for an action (what the prompts ask the model to write)."""
    return f"<think>{thought}</think><answer>{action.to_answer()}</answer>"


class RandomAgent:
    """Uniform random action type and points; deterministic in (seed, record id).

    Args:
      seed: the base seed.
    """

    name = "random"

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    def _one(self, q: Query) -> Action:
        rng = np.random.default_rng([self.seed, zlib.crc32(q.record_id.encode())])
        s = q.sample
        h, w = s.image.shape[:2]
        vocab = prompts.prompt_actions(s)
        t = vocab[int(rng.integers(len(vocab)))]

        def pt() -> tuple[float, float]:
            return float(rng.integers(w)), float(rng.integers(h))

        if t in (ActionType.CLICK, ActionType.LONG_PRESS, ActionType.MOVETO):
            return Action(t, point=pt())
        words = s.instruction.split() or ["text"]
        if t is ActionType.INPUT_TEXT:
            return Action(t, point=pt(), text=words[int(rng.integers(len(words)))])
        if t is ActionType.OPEN_APP:
            return Action(t, text=words[int(rng.integers(len(words)))])
        if t is ActionType.SCROLL:
            return Action(t, direction=Direction(int(rng.integers(1, 5))))
        return Action(t)

    def act(self, queries: Sequence[Query]) -> list[Response]:
        return [Response(format_response(self._one(q), "random")) for q in queries]


class CentreAgent:
    """Always the image centre: click (GUI prompts) or moveto (embodied prompts)."""

    name = "centre"

    def act(self, queries: Sequence[Query]) -> list[Response]:
        out = []
        for q in queries:
            h, w = q.sample.image.shape[:2]
            t = ActionType.CLICK if q.sample.task == "gui" else ActionType.MOVETO
            out.append(Response(format_response(Action(t, point=(float(w // 2), float(h // 2))), "centre")))
        return out


class OracleAgent:
    """Answers `sample.action` (the ground truth, or the closed-loop oracle's action)."""

    name = "oracle"

    def act(self, queries: Sequence[Query]) -> list[Response]:
        return [Response(format_response(q.sample.action, "oracle")) for q in queries]


class PolicyAgent:
    """The model policy (`models.policy.Policy`) behind the Agent protocol.

    Queries are grouped by (image shape, prompt kind) and sent in chunks padded to `batch_size` prompts (the
    last one repeated), so the jitted sampler sees few distinct shapes. History points are rendered in the
    model-input frame (the frame the model answers in), as in training.

    Args:
      policy: a loaded Policy.
      batch_size: prompts per generate call (fixed B).
      max_new_tokens: response budget.
      greedy: greedy decoding (the paper's evaluation setting); else temperature / top_p sampling.
      temperature, top_p: sampling controls when not greedy.
      seed: sampling seed (ignored when greedy).
      name: the agent's name in reports.
    """

    def __init__(
        self,
        policy: Any,
        *,
        batch_size: int = 8,
        max_new_tokens: int = 256,
        greedy: bool = True,
        temperature: float = 1.0,
        top_p: float = 1.0,
        seed: int = 0,
        name: str = "policy",
    ):
        if batch_size < 1 or max_new_tokens < 1:
            raise ValueError(
                f"batch_size and max_new_tokens must be >= 1, got {batch_size}, {max_new_tokens}"
            )
        self.policy, self.batch_size, self.max_new_tokens = policy, batch_size, max_new_tokens
        self.greedy, self.temperature, self.top_p, self.seed, self.name = (
            greedy,
            temperature,
            top_p,
            seed,
            name,
        )
        self.calls = 0

    def act(self, queries: Sequence[Query]) -> list[Response]:
        groups: dict[tuple, list[int]] = {}
        for i, q in enumerate(queries):
            groups.setdefault((q.sample.image.shape, q.sample.task), []).append(i)
        out: list[Response | None] = [None] * len(queries)
        enc = self.policy.encoder
        for key in sorted(groups, key=repr):
            idx = groups[key]
            for j in range(0, len(idx), self.batch_size):
                part = idx[j : j + self.batch_size]
                built = [
                    prompts.policy_prompt(queries[i].sample, enc.image_processor, enc.prompt_style)
                    for i in part
                ]
                msgs = [m for m, _ in built]
                msgs += [msgs[-1]] * (self.batch_size - len(msgs))
                gen = self.policy.generate(
                    msgs,
                    None,
                    group_size=1,
                    max_new_tokens=self.max_new_tokens,
                    temperature=self.temperature,
                    top_p=self.top_p,
                    greedy=self.greedy,
                    seed=self.seed + self.calls,
                )
                self.calls += 1
                for k, i in enumerate(part):
                    out[i] = Response(gen.texts[k][0], built[k][1].scale_xy)
        return out  # type: ignore[return-value]


REFERENCE_AGENTS = {"random": RandomAgent, "centre": CentreAgent, "oracle": OracleAgent}


def _is_model_dir(path: str) -> bool:
    """An HF model directory: a config.json with a model_type (a training workdir's config.json has none)."""
    import json
    import os

    try:
        with open(os.path.join(path, "config.json")) as f:
            return "model_type" in json.load(f)
    except (OSError, ValueError):
        return False


def _checkpoint_as_model(path: str) -> str:
    """`path` itself, or an HF export of the orbax checkpoint that `path` names (see make_agent)."""
    import os
    import tempfile

    parent, leaf = os.path.split(os.path.normpath(path))
    if leaf.isdigit() and os.path.basename(parent) == "checkpoints":  # RUN/checkpoints/<step>
        run, step = os.path.dirname(parent), int(leaf)
    elif not _is_model_dir(path) and os.path.isdir(os.path.join(path, "checkpoints")):
        run, step = path, None  # a training workdir without an export: its latest checkpoint
    else:
        return path
    from navimaster_jax.train.checkpoint import export_checkpoint

    return export_checkpoint(run, tempfile.mkdtemp(prefix="navimaster_ckpt_"), step)


def make_agent(
    spec: str, *, seed: int = 0, policy_kwargs: dict[str, Any] | None = None, dtype: str = "float32"
) -> Agent:
    """An agent from a `--policy` value: "random", "centre", "oracle", or a model directory.

    A directory is an HF-format model (config.json), a run directory whose `export/` holds one (the
    trainer's final export), a run directory with only `checkpoints/` (its latest checkpoint), or one
    checkpoint `RUN/checkpoints/<step>`; a checkpoint is exported to a temporary HF directory first.

    Args:
      spec: the agent name or path.
      seed: the random agent's seed / the sampler's seed.
      policy_kwargs: PolicyAgent keyword arguments (batch_size, max_new_tokens, greedy, ...).
      dtype: "float32" or "bfloat16" for a model.

    Returns:
      The Agent.

    Raises:
      FileNotFoundError: when `spec` is neither a reference agent nor a model directory.
    """
    import os

    if spec == "random":
        return RandomAgent(seed)
    if spec in REFERENCE_AGENTS:
        return REFERENCE_AGENTS[spec]()
    path = spec
    if not _is_model_dir(path) and _is_model_dir(os.path.join(path, "export")):
        path = os.path.join(path, "export")
    path = _checkpoint_as_model(path)
    if not os.path.isfile(os.path.join(path, "config.json")):
        raise FileNotFoundError(
            f"--policy={spec!r}: not one of {sorted(REFERENCE_AGENTS)} and no HF model directory "
            f"(config.json) at {spec} or {os.path.join(spec, 'export')}"
        )
    import jax.numpy as jnp

    from navimaster_jax.models.policy import Policy

    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    policy = Policy.from_pretrained(path, getattr(jnp, dtype))
    return PolicyAgent(
        policy, seed=seed, name=os.path.basename(os.path.normpath(spec)) or "policy", **(policy_kwargs or {})
    )
