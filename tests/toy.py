"""A toy pointing dataset for tests: plain images with one coloured square, and a stand-in parser.

Each trajectory is one step: "point to the <colour> square" with the ground-truth point at the square's
centre — embodied affordance samples (moveto, short prompt, no history) and GUI samples (click, the GUI
prompt with a one-step history) — written in the data/dataset.py format so the GRPO loop reads them
exactly like collected data.

`toy_parse_response` is a stand-in parser for plumbing runs (config.rollout.parser = "toy_hash", registered
when this module is imported): an
untrained stand-in never writes `<think>…</think><answer>…</answer>`, so every reward would be 0 and every
advantage 0. It maps any text deterministically (crc32) to a click or moveto at a point in [0, 96) × [0, 64)
of the model frame, so rewards differ within a group and the update has a signal. Never use it for a real
run.

Run as a script, it registers the parser and then runs another script with the remaining arguments, so a
test can start `python tests/toy.py experiments/grpo.py --config.rollout.parser=toy_hash …` in a subprocess.
"""

from __future__ import annotations

import importlib.util
import os
import runpy
import sys
import zlib

import numpy as np

from navimaster_jax.actions import Action, ActionType, Domain, ParsedResponse, ParseStatus, register_parser
from navimaster_jax.data.dataset import INDEX_NAME, DatasetWriter
from navimaster_jax.data.trajectory import Step, Trajectory

TOY_PARSER = "toy_hash"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

COLOURS = {"red": (220, 30, 30), "green": (30, 180, 60), "blue": (40, 60, 220)}


def square_image(
    rng: np.random.Generator, size: tuple[int, int], side: int
) -> tuple[np.ndarray, str, tuple[int, int]]:
    """(image uint8 (H, W, 3), colour name, centre (x, y)) of a random square on a grey background."""
    h, w = size
    img = np.full((h, w, 3), 128, np.uint8)
    name = list(COLOURS)[int(rng.integers(len(COLOURS)))]
    x0, y0 = int(rng.integers(0, w - side)), int(rng.integers(0, h - side))
    img[y0 : y0 + side, x0 : x0 + side] = COLOURS[name]
    return img, name, (x0 + side // 2, y0 + side // 2)


def toy_trajectories(
    n_embodied: int, n_gui: int, *, size: tuple[int, int] = (56, 84), side: int = 14, seed: int = 0
) -> list[Trajectory]:
    """The toy trajectories (embodied first, then GUI).

    Args:
      n_embodied: affordance trajectories (one moveto step each).
      n_gui: GUI trajectories (two click steps each, so the second sample has a history).
      size: (H, W) of every image.
      side: square side in pixels.
      seed: RNG seed.

    Returns:
      Trajectories ready for DatasetWriter.
    """
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_embodied):
        img, name, c = square_image(rng, size, side)
        depth = np.full(size, 2.0, np.float32)
        step = Step(
            image=img,
            action=Action(ActionType.MOVETO, point=c),
            thought=f"The {name} square is here.",
            depth=depth,
        )
        out.append(
            Trajectory(
                instruction=f"Point to the {name} square.",
                domain=Domain.EMBODIED,
                steps=[step],
                source="toy_squares",
                episode_id=f"emb{i}",
                meta={"task": "affordance"},
            )
        )
    for i in range(n_gui):
        steps = []
        for _ in range(2):
            img, name, c = square_image(rng, size, side)
            steps.append(
                Step(image=img, action=Action(ActionType.CLICK, point=c), thought=f"Tap the {name} one.")
            )
        out.append(
            Trajectory(
                instruction="Tap the coloured squares.",
                domain=Domain.GUI,
                steps=steps,
                source="toy_squares",
                episode_id=f"gui{i}",
            )
        )
    return out


def write_toy_dataset(out_dir: str | os.PathLike, n_embodied: int = 4, n_gui: int = 2, **kwargs) -> str:
    """Writes `toy_trajectories(...)` to a dataset directory (skipped if it already has an index).

    Returns:
      The directory path.
    """
    out = os.fspath(out_dir)
    if os.path.exists(os.path.join(out, INDEX_NAME)):
        return out
    with DatasetWriter(out) as w:
        for traj in toy_trajectories(n_embodied, n_gui, **kwargs):
            w.append(traj)
    return out


def tiny_assets(root: str | os.PathLike) -> tuple[str, str]:
    """(model, data) under `root`: the tiny stand-in (seed 0) and a toy dataset of 4 embodied + 2 GUI
    trajectories, the inputs of a tiny trainer run (tiny_config)."""
    from navimaster_jax.models.standin import write_standin

    model = write_standin(os.path.join(root, "model"), preset="tiny", seed=0)
    return model, write_toy_dataset(os.path.join(root, "data"), n_embodied=4, n_gui=2)


def toy_parse_response(text: str) -> ParsedResponse:
    """A deterministic pseudo-parse of any text into a click / moveto (module docstring)."""
    h = zlib.crc32(text.encode("utf-8", "replace"))
    kind = ActionType.CLICK if h & 1 else ActionType.MOVETO
    point = (float((h >> 1) % 96), float((h >> 8) % 64))
    return ParsedResponse(ParseStatus.OK, Action(kind, point=point), "", "")


def tiny_config(model_dir: str, data_dir: str, steps: int | None = None, **overrides):
    """configs/tiny.py with a model and dataset set, the toy parser (varying rewards) and dotted overrides."""
    spec = importlib.util.spec_from_file_location("tiny_cfg", os.path.join(ROOT, "configs", "tiny.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    c = mod.get_config("")
    c.model_path, c.data.dataset_dirs, c.rollout.parser = model_dir, data_dir, TOY_PARSER
    if steps is not None:
        c.total_steps = steps
    for key, value in overrides.items():
        *parents, leaf = key.split(".")
        node = c
        for p in parents:
            node = node[p]
        node[leaf] = value
    return c


register_parser(TOY_PARSER, toy_parse_response)


def _sigkill_self_when(spec: str) -> None:
    """TOY_SIGKILL_WHEN="<rank>:<path>": process <rank> of a launched run SIGKILLs itself as soon as <path>
    exists (e.g. the run's step-1 checkpoint: killed while it trains step 2), after writing the time to
    <path>.killed. Tests of a rank dying mid-run (tests/test_multiprocess.py)."""
    import signal
    import threading
    import time

    rank, path = spec.split(":", 1)
    if os.environ.get("JAX_PROCESS_ID", "0") != rank:
        return

    def watch():
        while not os.path.exists(path):
            time.sleep(0.02)
        with open(path + ".killed", "w") as f:
            f.write(repr(time.time()))
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, daemon=True).start()


if __name__ == "__main__":
    if os.environ.get("TOY_SIGKILL_WHEN"):
        _sigkill_self_when(os.environ["TOY_SIGKILL_WHEN"])
    script, *rest = sys.argv[1:]
    sys.argv = [script, *rest]
    runpy.run_path(script, run_name="__main__")


def one_room_scene():
    """One empty 6 × 6 m room with walls around it, and a bed-sized box in its far half (embodied tests)."""
    from navimaster_jax.envs.embodied.scene import Category, scene_from_boxes

    walls = [
        {"lo": (-0.1, 0, -0.1), "hi": (6.1, 2.6, 0), "category": Category.WALL},
        {"lo": (-0.1, 0, 6), "hi": (6.1, 2.6, 6.1), "category": Category.WALL},
        {"lo": (-0.1, 0, 0), "hi": (0, 2.6, 6), "category": Category.WALL},
        {"lo": (6, 0, 0), "hi": (6.1, 2.6, 6), "category": Category.WALL},
        {"center": (3.0, 0.4, 5.0), "half": (0.4, 0.4, 0.4), "category": Category.BED},
    ]
    return scene_from_boxes(walls, bounds=(0, 0, 6, 6))
