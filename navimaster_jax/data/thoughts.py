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
  the sampler); `OpenAIChatThoughtGenerator` (an OpenAI-compatible chat-completions client on the `openai`
  package: bounded concurrency, the SDK's retries, a request-hash disk cache, resumable runs) lives in
  `data/thought_client.py`.

The GUI "after" image of the last step is the final screenshot, which a Trajectory does not store: give
the generators a `final_frame_fn(trajectory) -> image | None` (for simulator data `gui_sim_final_frame`,
which replays the episode), or the prompt says the step has no after screenshot. `annotate_dataset` runs
a generator over a dataset directory into another one, resumably.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import os
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np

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


def step_request(
    traj: Trajectory, step_index: int, final_frame_fn: FinalFrameFn | None = None
) -> ThoughtRequest:
    """`build_request` for a generator: the last GUI step's after-image comes from `final_frame_fn`.

    Args:
      traj: the trajectory.
      step_index: which step.
      final_frame_fn: the GUI screenshot after the trajectory's last action, or None (no after image).

    Returns:
      The ThoughtRequest.
    """
    last_gui = traj.domain == Domain.GUI and step_index == len(traj.steps) - 1
    after = final_frame_fn(traj) if final_frame_fn is not None and last_gui else None
    return build_request(traj, step_index, after)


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
        req = step_request(trajectory, step_index, self.final_frame_fn)
        out = self.generate_fn(policy_messages(req), list(req.images))
        if not isinstance(out, str):
            raise TypeError(
                f"PolicyThoughtGenerator: generate_fn returned {type(out).__name__}, expected str"
            )
        return clean_thought(out)

    @classmethod
    def from_policy(
        cls, policy: Any, *, max_new_tokens: int = 128, final_frame_fn: FinalFrameFn | None = None
    ) -> PolicyThoughtGenerator:
        """Thoughts from a `models.policy.Policy` (e.g. `Policy.from_pretrained(dir)`), greedy decoding.

        Args:
          policy: anything with the Policy `generate(messages_list, images_list, *, group_size,
            max_new_tokens, greedy)` method returning Generations with `.texts[b][g]`.
          max_new_tokens: the thought's token budget.
          final_frame_fn: see the class docstring.
        """

        def generate_fn(messages: list[dict[str, Any]], images: list[np.ndarray]) -> str:
            out = policy.generate(
                [messages], [images], group_size=1, max_new_tokens=max_new_tokens, greedy=True
            )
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
