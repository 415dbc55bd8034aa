"""Reasoning-thought generation ⟨I, o_i, a_i, [o_{i+1}]⟩ → t_i (paper eq. 4, appendix A).

The paper asks GPT-4o, given the instruction, the step's observation (labelled "before"; for embodied
moveto steps the target marked "Next point"), the action and, for GUI steps only, the next screenshot
(labelled "after"), for a ~60-word first-person reason for the action. This module holds:

* the two prompts of appendix A (`EMBODIED_THOUGHT_PROMPT`, `GUI_THOUGHT_PROMPT`) and `build_request`,
  which fills them and draws the labels/markers (`data/annotate.py`);
* the `ThoughtGenerator` interface: `generate(trajectory, step_index) -> str`, batched
  `annotate(trajectories)` / streaming `iter_annotate(...)` returning trajectories with thoughts (inputs
  are never modified);
* `TemplateThoughtGenerator` (deterministic text from the action, task and target; the stand-in pipeline),
  `PolicyThoughtGenerator` (our own policy through a `generate_fn(messages, images) -> str` callable, e.g.
  the sampler), and `OpenAIChatThoughtGenerator` (an OpenAI-compatible chat-completions client on the
  standard library: bounded concurrency, retries with backoff, a request-hash disk cache, resumable runs).

The GUI "after" image of the last step is the final screenshot, which a Trajectory does not store: give
the generators a `final_frame_fn(trajectory) -> image | None` (for simulator data `gui_sim_final_frame`,
which replays the episode), or the prompt says the step has no after screenshot. `annotate_dataset` runs
a generator over a dataset directory into another one, resumably.
"""

from __future__ import annotations

import abc
import base64
import collections
import concurrent.futures
import dataclasses
import email.utils
import hashlib
import http.client
import io
import json
import logging
import os
import random
import re
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np
from PIL import Image

from navimaster_jax.actions import Action, ActionType, Domain
from navimaster_jax.data.annotate import draw_corner_label, draw_point_marker
from navimaster_jax.data.dataset import DatasetWriter, read_dataset
from navimaster_jax.data.trajectory import Trajectory

# Appendix A, "Embodied Thought Generation Prompt" (the action list and notices as the paper gives them).
EMBODIED_THOUGHT_PROMPT = """You are a robot in an unfamiliar environment. Now I want you to give the reason for your action.

Your action can be in the following list:
- Based on the image, predict the optimal location to move next to finish the task. Use the coordinates (x, y) (x is the pixel from left to right and y is the pixel from top to bottom) to indicate where you want to move to: {{"action_type": "move", "x": <position in horizontal (width)>, "y": <position in vertical (height)>}}.
- Turn left: {{"action_type": "turn_left"}}.
- Turn right: {{"action_type": "turn_right"}}.
- Turn around: {{"action_type": "turn_around"}}.
- Move the camera angle downward: {{"action_type": "look_down"}}.
- Based on the image, if you find the target and the target is close enough, please stop to indicate that you want to stop: {{"action_type": "stop"}}.

You will be given the view before you performed the action (which has a text label "before" on the bottom right), the action you chose, and the task.

This is the action you performed: {action}
This is the task: {task} (the picture and action is one of the steps to finish the task)

By inspecting the picture and the action performed, give a brief reason of this step. You should carefully inspect the environment and give your analysis for why to do such action rather than other actions.

If moving to a position, explain why moving to that position based on the current environment. Avoid generic reasons like "get closer to the target."

NOTICES:
1. Coordinates are absolute coordinates (a center point defined by top-left and bottom-right coordinates).
2. If the action type is "move", the point will be labeled as "Next point" in the before image.
3. Remember that you should give the answer from a first-person perspective and keep it around 60 words and in a single line.
4. Don't limit yourself to begin with "I...". Try any other possible sentence structure (like exchanging the position of the description and the target) if it does not influence the meaning."""

# Appendix A, "GUI Thought Generation Prompt".
GUI_THOUGHT_PROMPT = """You are an agent who can operate an Android phone on behalf of a user.
Now I want you to give the reason for your action.

You will be given the screenshot before you performed the action (which has a text label "before" on the bottom right), the action you chose (together with the reason), and the screenshot after the action was performed (which has a text label "after" on the bottom right).

This is the action you picked: {action}

This is the task: {task}
(The screenshots and action are one of the steps to finish the task)

This is the instruction: {instruction}
(The instruction to solve the task)

This is the related apps: {apps}
(Apps in the reason you output cannot go beyond the range of the app list)

By comparing the two screenshots and the action performed, give a brief reason of this step.
The reason should include the detailed description for the action and the target to do so, but avoid any description related to the after screenshot.

Requirements:
- Use first-person perspective.
- Keep the response around 60 words and in a single line.
- Do not begin every sentence with "I"; feel free to vary the structure as long as the meaning remains clear."""

NO_AFTER_NOTE = "\n\n(This is the last step of the episode: no after screenshot is available.)"
BEFORE, AFTER, NEXT_POINT = "before", "after", "Next point"


@dataclasses.dataclass(frozen=True)
class ThoughtRequest:
    """The filled prompt of one step.

    Attributes:
      text: the prompt text.
      images: annotated images in prompt order: before[, after], uint8 (H, W, 3).
      key: (source, episode_id, step_index).
    """

    text: str
    images: tuple[np.ndarray, ...]
    key: tuple[str, str, int]


def embodied_action_text(action: Action) -> str:
    """The action in the embodied prompt's own JSON ("move" with x, y for moveto)."""
    if action.type == ActionType.MOVETO:
        x, y = action.point
        return json.dumps({"action_type": "move", "x": round(x), "y": round(y)})
    return json.dumps({"action_type": action.type.name.lower()})


def gui_action_text(action: Action) -> str:
    """The action as the GUI answer element JSON (`Action.to_dict`)."""
    return json.dumps(action.to_dict(), ensure_ascii=False)


def build_request(traj: Trajectory, step_index: int, after_image: np.ndarray | None = None) -> ThoughtRequest:
    """Fills the domain's appendix-A prompt for one step and draws the labels / marker.

    Args:
      traj: the trajectory.
      step_index: which step.
      after_image: GUI only: the screenshot after the action when it is not the next step's image (the
        last step); by default the next step's observation.

    Returns:
      The ThoughtRequest.
    """
    if not 0 <= step_index < len(traj.steps):
        raise IndexError(
            f"step_index {step_index} out of range for trajectory {traj.episode_id!r} with {len(traj.steps)} steps"
        )
    step = traj.steps[step_index]
    key = (traj.source, traj.episode_id, step_index)
    if traj.domain == Domain.EMBODIED:
        before = step.image
        if step.action.type == ActionType.MOVETO:
            before = draw_point_marker(before, step.action.point, NEXT_POINT)
        text = EMBODIED_THOUGHT_PROMPT.format(action=embodied_action_text(step.action), task=traj.instruction)
        return ThoughtRequest(text, (draw_corner_label(before, BEFORE),), key)
    if after_image is None and step_index + 1 < len(traj.steps):
        after_image = traj.steps[step_index + 1].image
    apps = traj.meta.get("apps") or ([step.meta["app"]] if step.meta.get("app") else [])
    text = GUI_THOUGHT_PROMPT.format(
        action=gui_action_text(step.action),
        task=traj.instruction,
        instruction=step.meta.get("step_instruction") or traj.instruction,
        apps=", ".join(apps) if apps else "unknown",
    )
    images = [draw_corner_label(step.image, BEFORE)]
    if after_image is not None:
        images.append(draw_corner_label(after_image, AFTER))
    else:
        text += NO_AFTER_NOTE
    return ThoughtRequest(text, tuple(images), key)


def policy_messages(request: ThoughtRequest) -> list[dict[str, Any]]:
    """The request as transformers multimodal chat messages (images as placeholders, in order)."""
    content: list[dict[str, Any]] = [{"type": "image"} for _ in request.images]
    content.append({"type": "text", "text": request.text})
    return [{"role": "user", "content": content}]


def clean_thought(text: str) -> str:
    """One line, no surrounding quotes or think tags (the prompts ask for a single line)."""
    text = text.replace("<think>", " ").replace("</think>", " ")
    text = " ".join(text.split())
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "\"'":
        text = text[1:-1].strip()
    return text


class ThoughtGenerator(abc.ABC):
    """Produces t_i for step i of a trajectory."""

    @abc.abstractmethod
    def generate(self, trajectory: Trajectory, step_index: int) -> str:
        """The thought of one step.

        Args:
          trajectory: the trajectory.
          step_index: which step.

        Returns:
          The thought, one line.
        """

    def iter_annotate(self, trajectories: Iterable[Trajectory]) -> Iterator[Trajectory]:
        """Yields a copy of each trajectory with every step's thought filled, in input order."""
        for traj in trajectories:
            yield with_thoughts(traj, [self.generate(traj, i) for i in range(len(traj.steps))])

    def annotate(self, trajectories: Iterable[Trajectory]) -> list[Trajectory]:
        """Batched form of `iter_annotate`.

        Args:
          trajectories: the trajectories (not modified).

        Returns:
          New trajectories with thoughts.
        """
        return list(self.iter_annotate(trajectories))


FinalFrameFn = Callable[[Trajectory], "np.ndarray | None"]


def _final_frame(fn: FinalFrameFn | None, traj: Trajectory, step_index: int) -> np.ndarray | None:
    if fn is None or traj.domain != Domain.GUI or step_index != len(traj.steps) - 1:
        return None
    return fn(traj)


def gui_sim_final_frame(traj: Trajectory) -> np.ndarray | None:
    """The final screenshot of a `gui_sim` trajectory (rebuilt by replaying it), None for other sources."""
    if traj.source != "gui_sim":
        return None
    from navimaster_jax.envs.gui.expert import replay  # the simulator loads only when asked for

    return replay(traj)[1][-1]


def with_thoughts(traj: Trajectory, thoughts: Sequence[str]) -> Trajectory:
    """A copy of `traj` whose steps carry `thoughts` (images are shared, not copied)."""
    if len(thoughts) != len(traj.steps):
        raise ValueError(
            f"trajectory {traj.episode_id!r}: {len(thoughts)} thoughts for {len(traj.steps)} steps"
        )
    steps = [dataclasses.replace(s, thought=t) for s, t in zip(traj.steps, thoughts)]
    return dataclasses.replace(traj, steps=steps)


class PolicyThoughtGenerator(ThoughtGenerator):
    """Thoughts from our own policy: `generate_fn(messages, images) -> str` (the trainer passes the sampler).

    Args:
      generate_fn: receives `policy_messages(request)` and the list of annotated images (uint8 arrays, in
        the order of the image placeholders) and returns the generated text.
      final_frame_fn: the GUI screenshot after a trajectory's last action, or None (see module docstring).
    """

    def __init__(
        self,
        generate_fn: Callable[[list[dict[str, Any]], list[np.ndarray]], str],
        final_frame_fn: FinalFrameFn | None = None,
    ):
        if not callable(generate_fn):
            raise TypeError("PolicyThoughtGenerator: generate_fn must be callable")
        self.generate_fn = generate_fn
        self.final_frame_fn = final_frame_fn

    def generate(self, trajectory: Trajectory, step_index: int) -> str:
        req = build_request(trajectory, step_index, _final_frame(self.final_frame_fn, trajectory, step_index))
        out = self.generate_fn(policy_messages(req), list(req.images))
        if not isinstance(out, str):
            raise TypeError(
                f"PolicyThoughtGenerator: generate_fn returned {type(out).__name__}, expected str"
            )
        return clean_thought(out)

    @classmethod
    def from_policy(cls, policy: Any, *, max_new_tokens: int = 128,
                    final_frame_fn: FinalFrameFn | None = None) -> PolicyThoughtGenerator:
        """Thoughts from a `models.policy.Policy` (e.g. `Policy.from_pretrained(dir)`), greedy decoding.

        Args:
          policy: anything with the Policy `generate(messages_list, images_list, *, group_size,
            max_new_tokens, greedy)` method returning Rollouts with `.texts[b][g]`.
          max_new_tokens: the thought's token budget.
          final_frame_fn: see the class docstring.
        """

        def generate_fn(messages: list[dict[str, Any]], images: list[np.ndarray]) -> str:
            out = policy.generate([messages], [images], group_size=1, max_new_tokens=max_new_tokens, greedy=True)
            return out.texts[0][0]

        return cls(generate_fn, final_frame_fn)


_GUI_TEMPLATES: dict[ActionType, tuple[str, ...]] = {
    ActionType.CLICK: (
        "To {goal}, I tap the '{target}' {kind} on this {app} screen.",
        "The '{target}' {kind} is what moves me toward my goal to {goal}, so I tap it.",
        "Tapping '{target}' is the next move here; it is the way to {goal}.",
    ),
    ActionType.LONG_PRESS: (
        "Holding down '{target}' opens its options, which I need to {goal}.",
        "To {goal}, I long-press '{target}' to select it first.",
    ),
    ActionType.INPUT_TEXT: (
        "Typing '{text}' into the {target} field is needed to {goal}.",
        "I enter '{text}' in the {target} box so I can {goal}.",
    ),
    ActionType.SCROLL: (
        "'{target}' is not visible yet, so I scroll {direction} through the list to find it and {goal}.",
        "Scrolling {direction} should reveal '{target}', which I need to {goal}.",
    ),
    ActionType.NAVIGATE_HOME: ("This screen does not help me {goal}, so I return to the home screen first.",),
    ActionType.NAVIGATE_BACK: (
        "This page is off my path to {goal}; going back gets me to where I can continue.",
    ),
    ActionType.OPEN_APP: (
        "To {goal}, I open the {text} app directly.",
        "The {text} app is where I can {goal}, so I launch it.",
    ),
    ActionType.WAIT: ("The screen is still loading, so I wait for it before I continue to {goal}.",),
}
_EMB_TEMPLATES: dict[ActionType, tuple[str, ...]] = {
    ActionType.MOVETO: (
        "The open floor {where} looks like the best way toward the {target}, so I move to ({x}, {y}).",
        "Heading {where} to ({x}, {y}) keeps me on a clear path to find the {target}.",
    ),
    ActionType.TURN_LEFT: ("No {target} is in view ahead, so I turn left to check that side of the room.",),
    ActionType.TURN_RIGHT: (
        "Nothing ahead looks like the {target}; turning right lets me look over the other side.",
    ),
    ActionType.TURN_AROUND: (
        "The way ahead is blocked and shows no {target}, so I turn around to search behind me.",
    ),
    ActionType.LOOK_DOWN: (
        "Looking down shows the floor right in front of me, so I can pick a safe spot near the {target}.",
    ),
    ActionType.STOP: ("The {target} is right in front of me, within about a meter, so I stop here.",),
}


class TemplateThoughtGenerator(ThoughtGenerator):
    """Deterministic 1–2 sentence first-person thoughts from the action, the task and the target.

    The phrasing varies by a hash of (episode, step, seed); the same inputs always give the same text.
    GUI targets come from `Step.meta["element_label"]` (the simulator's) or the instruction; embodied
    targets from `Trajectory.meta["target_category"]`.

    Args:
      seed: changes which phrasing each step gets.
    """

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    def generate(self, trajectory: Trajectory, step_index: int) -> str:
        step = trajectory.steps[step_index]
        a = step.action
        pick = zlib.crc32(f"{trajectory.source}/{trajectory.episode_id}/{step_index}/{self.seed}".encode())
        goal = _goal_phrase(trajectory.instruction)
        if trajectory.domain == Domain.EMBODIED:
            target = trajectory.meta.get("target_category") or "target"
            options = _EMB_TEMPLATES[a.type]
            where = ""
            x = y = 0
            if a.point is not None:
                w, h = step.image_size
                x, y = round(a.point[0]), round(a.point[1])
                side = "to the left" if x < w / 3 else "to the right" if x > 2 * w / 3 else "straight ahead"
                where = f"{side}, {'close by' if y > 0.7 * h else 'further away'}"
            return options[pick % len(options)].format(target=target, where=where, x=x, y=y)
        options = _GUI_TEMPLATES[a.type]
        label = step.meta.get("element_label") or (a.text or "the target")
        kind = {
            "toggle_row": "switch",
            "row": "item",
            "icon": "app icon",
            "key": "key",
            "text_button": "button",
        }.get(step.meta.get("element_kind"), "button")
        text = a.text or ""
        if a.type == ActionType.SCROLL:
            instr = step.meta.get("step_instruction", "")
            label = instr.rsplit(" find ", 1)[-1] if " find " in instr else "the item I need"
        return options[pick % len(options)].format(
            goal=goal,
            target=label,
            kind=kind,
            text=text,
            app=step.meta.get("app") or "current",
            direction=a.direction.name.lower(),
        )


def _goal_phrase(instruction: str) -> str:
    """'Send 'hi' to Bob' → "send 'hi' to Bob" (the goal as a verb phrase)."""
    s = instruction.strip().rstrip(".?!")
    return s[:1].lower() + s[1:] if s else "finish the task"


# ---- OpenAI-compatible chat-completions client ------------------------------------------------------------

logger = logging.getLogger(__name__)
_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_LOOPBACK = {"127.0.0.1", "localhost", "::1"}


class ThoughtGenerationError(RuntimeError):
    """A thought could not be generated (HTTP error, retries exhausted, malformed reply, missing key)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class OpenAIChatConfig:
    """Settings of `OpenAIChatThoughtGenerator`.

    Attributes:
      base_url: API root ("https://api.openai.com/v1", a vLLM server "http://127.0.0.1:8000/v1"); requests
        go to `{base_url}/chat/completions`.
      model: model name (GPT-4o in the paper).
      api_key_env: the NAME of the environment variable that holds the key, read at each request (the key
        never enters the config, caches, logs or errors); None sends no Authorization header.
      cache_dir: response cache directory (one JSON file per request hash).
      max_concurrency: most requests in flight at once.
      timeout_s: socket timeout of one attempt.
      max_retries: retries after the first attempt on 429, 5xx, timeouts and connection errors.
      backoff_base_s, backoff_max_s: wait before retry k is backoff_base_s·2^k (+ up to 10% jitter), at most
        backoff_max_s; a 429's Retry-After (seconds, fractional accepted, or an HTTP date) replaces it.
      max_tokens, temperature: sampling parameters (part of the request hash).
    """

    base_url: str = "https://api.openai.com/v1"
    model: str = "gpt-4o"
    api_key_env: str | None = "OPENAI_API_KEY"
    cache_dir: str = "runs/thought_cache"
    max_concurrency: int = 4
    timeout_s: float = 60.0
    max_retries: int = 5
    backoff_base_s: float = 1.0
    backoff_max_s: float = 60.0
    max_tokens: int = 200
    temperature: float = 0.0

    def __post_init__(self) -> None:
        u = urllib.parse.urlsplit(self.base_url)
        if u.scheme not in ("http", "https") or not u.netloc:
            raise ValueError(f"OpenAIChatConfig.base_url must be an http(s) URL, got {self.base_url!r}")
        if self.api_key_env is not None and not _ENV_NAME.fullmatch(self.api_key_env):
            # never echo the value: a pasted key is the likely mistake
            raise ValueError(
                "OpenAIChatConfig.api_key_env must be the NAME of an environment variable (letters, digits, _), not a key"
            )
        for name, ok in (
            ("max_concurrency", self.max_concurrency >= 1),
            ("timeout_s", self.timeout_s > 0),
            ("max_retries", self.max_retries >= 0),
            ("backoff_base_s", self.backoff_base_s >= 0),
            ("backoff_max_s", self.backoff_max_s >= 0),
            ("max_tokens", self.max_tokens >= 1),
            ("temperature", 0.0 <= self.temperature <= 2.0),
            ("cache_dir", bool(self.cache_dir)),
        ):
            if not ok:
                raise ValueError(f"OpenAIChatConfig.{name} is out of range: {getattr(self, name)!r}")


def png_data_url(image: np.ndarray) -> str:
    """A uint8 (H, W, 3) image as a base64 PNG data URL (deterministic bytes for equal pixels)."""
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def request_hash(body: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of the request body (model, messages, sampling; never the key)."""
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _retry_after(value: str | None) -> float | None:
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def read_progress(path: str) -> set[tuple[str, str]]:
    """(source, episode_id) of the trajectories a previous `iter_annotate` run finished (a torn last line from
    a crash is ignored; a missing file means nothing was done)."""
    done: set[tuple[str, str]] = set()
    if not os.path.exists(path):
        return done
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                d = json.loads(line)
                done.add((d["source"], d["episode_id"]))
            except (ValueError, KeyError, TypeError):
                continue
    return done


class OpenAIChatThoughtGenerator(ThoughtGenerator):
    """Thoughts from an OpenAI-compatible chat-completions endpoint (GPT-4o in the paper).

    Each step's prompt and annotated images (base64 PNG data URLs) form one request; its sha256 keys an
    on-disk cache, so a rerun over the same data makes no new calls. `iter_annotate` runs the steps of a
    window of trajectories concurrently (at most `max_concurrency` requests in flight, also when
    `generate` is called from several threads) and appends finished (source, episode_id) to
    `progress_path`.

    Args:
      config: the OpenAIChatConfig.
      final_frame_fn: the GUI screenshot after a trajectory's last action, or None (see module docstring).
    """

    def __init__(self, config: OpenAIChatConfig, final_frame_fn: FinalFrameFn | None = None):
        self.config = config
        self.final_frame_fn = final_frame_fn
        self._slots = threading.BoundedSemaphore(config.max_concurrency)
        self._lock = threading.Lock()
        self.stats = {"http_calls": 0, "retries": 0, "cache_hits": 0, "generated": 0}
        os.makedirs(config.cache_dir, exist_ok=True)
        host = urllib.parse.urlsplit(config.base_url).hostname or ""
        # loopback servers are reached directly, never through an environment proxy
        handlers = [urllib.request.ProxyHandler({})] if host in _LOOPBACK else []
        self._opener = urllib.request.build_opener(*handlers)

    def __repr__(self) -> str:
        c = self.config
        return f"OpenAIChatThoughtGenerator(base_url={c.base_url!r}, model={c.model!r}, api_key_env={c.api_key_env!r})"

    def request_body(self, request: ThoughtRequest) -> dict[str, Any]:
        """The chat-completions JSON body of a request (text first, then the images in order)."""
        content: list[dict[str, Any]] = [{"type": "text", "text": request.text}]
        content += [{"type": "image_url", "image_url": {"url": png_data_url(im)}} for im in request.images]
        c = self.config
        return {
            "model": c.model,
            "messages": [{"role": "user", "content": content}],
            "max_tokens": c.max_tokens,
            "temperature": c.temperature,
        }

    def generate(self, trajectory: Trajectory, step_index: int) -> str:
        return self.complete(
            build_request(trajectory, step_index, _final_frame(self.final_frame_fn, trajectory, step_index))
        )

    def complete(self, request: ThoughtRequest) -> str:
        """The thought of one request: from the cache, else from the endpoint (then cached).

        Raises:
          ThoughtGenerationError: on a non-retryable HTTP error, exhausted retries or a malformed reply.
        """
        body = self.request_body(request)
        h = request_hash(body)
        path = os.path.join(self.config.cache_dir, h[:2], h + ".json")
        if os.path.exists(path):
            with open(path, encoding="utf-8") as f:
                thought = json.load(f)["thought"]
            with self._lock:
                self.stats["cache_hits"] += 1
            return thought
        with self._slots:
            thought = self._post(body)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(
                {"request_hash": h, "model": self.config.model, "key": list(request.key), "thought": thought},
                f,
            )
        os.replace(tmp, path)  # atomic: a crash leaves no half-written entry
        with self._lock:
            self.stats["generated"] += 1
        return thought

    def iter_annotate(
        self, trajectories: Iterable[Trajectory], progress_path: str | None = None, window: int = 8
    ) -> Iterator[Trajectory]:
        """Yields trajectories with thoughts, in input order, keeping up to `window` trajectories in flight."""
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=self.config.max_concurrency)
        pending: collections.deque = collections.deque()
        try:
            for traj in trajectories:
                pending.append((traj, [pool.submit(self.generate, traj, i) for i in range(len(traj.steps))]))
                while len(pending) > window:
                    yield self._finish(*pending.popleft(), progress_path)
            while pending:
                yield self._finish(*pending.popleft(), progress_path)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def _finish(self, traj: Trajectory, futures: list, progress_path: str | None) -> Trajectory:
        out = with_thoughts(traj, [f.result() for f in futures])
        if progress_path is not None:
            with self._lock, open(progress_path, "a", encoding="utf-8") as f:
                f.write(
                    json.dumps(
                        {"source": traj.source, "episode_id": traj.episode_id, "steps": len(traj.steps)}
                    )
                    + "\n"
                )
        return out

    # ---- HTTP --------------------------------------------------------------------------------------------

    def _api_key(self) -> str | None:
        name = self.config.api_key_env
        if name is None:
            return None
        key = os.environ.get(name)
        if not key:
            raise ThoughtGenerationError(
                f"environment variable {name} (OpenAIChatConfig.api_key_env) is not set"
            )
        return key

    def _post(self, body: dict[str, Any]) -> str:
        c = self.config
        url = c.base_url.rstrip("/") + "/chat/completions"
        data = json.dumps(body).encode()
        key = self._api_key()
        last = ""
        for attempt in range(c.max_retries + 1):
            headers = {"Content-Type": "application/json"}
            if key:
                headers["Authorization"] = f"Bearer {key}"
            req = urllib.request.Request(url, data=data, headers=headers, method="POST")
            delay = None
            with self._lock:
                self.stats["http_calls"] += 1
            try:
                with self._opener.open(req, timeout=c.timeout_s) as resp:
                    payload = resp.read()
                return _parse_reply(payload, url, key)
            except urllib.error.HTTPError as e:
                text = _scrub(_error_body(e), key)
                if e.code != 429 and not 500 <= e.code < 600:
                    raise ThoughtGenerationError(
                        f"chat completion at {url} failed: HTTP {e.code}: {text}"
                    ) from None
                last = f"HTTP {e.code}: {text}"
                if e.code == 429:
                    delay = _retry_after(e.headers.get("Retry-After"))
            except (TimeoutError, urllib.error.URLError, http.client.HTTPException, ConnectionError) as e:
                reason = getattr(e, "reason", e)
                last = (
                    f"timed out after {c.timeout_s}s"
                    if isinstance(reason, TimeoutError)
                    else f"connection error: {_scrub(str(reason), key)}"
                )
            if attempt == c.max_retries:
                break
            if delay is None:
                delay = c.backoff_base_s * 2**attempt * (1.0 + 0.1 * random.random())
            delay = min(delay, c.backoff_max_s)
            logger.warning(
                "chat completion %s (attempt %d of %d); retrying in %.2fs",
                last,
                attempt + 1,
                c.max_retries + 1,
                delay,
            )
            with self._lock:
                self.stats["retries"] += 1
            time.sleep(delay)
        raise ThoughtGenerationError(
            f"chat completion at {url} failed after {c.max_retries + 1} attempts: {last}"
        )


def _scrub(text: str, key: str | None) -> str:
    """Removes the key from text a server sent back (a misbehaving one may echo the request headers)."""
    return text.replace(key, "***") if key else text


def _error_body(e: urllib.error.HTTPError) -> str:
    try:
        raw = e.read(2000)
    except Exception:  # the body is diagnostics only
        raw = b""
    finally:
        e.close()
    return " ".join(raw.decode("utf-8", "replace").split())[:300]


def _parse_reply(payload: bytes, url: str, key: str | None) -> str:
    try:
        d = json.loads(payload)
        content = d["choices"][0]["message"]["content"]
        if isinstance(content, list):  # some servers return content parts
            content = " ".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str):
            raise TypeError("content is not a string")
    except (ValueError, KeyError, IndexError, TypeError) as e:
        snippet = _scrub(payload[:200].decode("utf-8", "replace"), key)
        raise ThoughtGenerationError(f"chat completion at {url}: malformed reply ({e}): {snippet}") from None
    thought = clean_thought(content)
    if not thought:
        raise ThoughtGenerationError(f"chat completion at {url}: empty thought")
    return thought


def annotate_dataset(
    generator: ThoughtGenerator, in_dir: str | os.PathLike, out_dir: str | os.PathLike, **iter_kw: Any
) -> dict[str, int]:
    """Writes every trajectory of dataset `in_dir` with thoughts into dataset `out_dir`, resumably.

    Trajectories already in `out_dir` are skipped, so a killed run continues where it stopped; with the
    OpenAI generator the request cache also makes the steps of a half-finished trajectory free.

    Args:
      generator: any ThoughtGenerator.
      in_dir: source dataset directory (data/dataset.py format).
      out_dir: destination dataset directory (created if missing).
      **iter_kw: passed to `generator.iter_annotate` (e.g. progress_path=, window= for the OpenAI client).

    Returns:
      {"written": n, "skipped_existing": m}.
    """
    counts = {"written": 0, "skipped_existing": 0}
    with DatasetWriter(out_dir) as writer:
        done = writer.keys()

        def todo() -> Iterator[Trajectory]:
            for traj in read_dataset(in_dir):
                if (traj.source, traj.episode_id) in done:
                    counts["skipped_existing"] += 1
                    continue
                yield traj

        for traj in generator.iter_annotate(todo(), **iter_kw):
            writer.append(traj)
            counts["written"] += 1
    return counts
