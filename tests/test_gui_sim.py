"""Tests of the synthetic GUI simulator (navimaster_jax/envs/gui)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navimaster_jax.actions import Action, ActionType, Direction, Domain, direction_from_swipe
from navimaster_jax.envs.gui import (
    KINDS,
    ExpertSolver,
    Geometry,
    GuiSimulator,
    Task,
    generate_expert_trajectories,
    replay,
    sample_task,
)
from navimaster_jax.envs.gui.apps.calculator import evaluate_expression

RES = ((1080, 2400), (720, 1280), (1080, 1920))
SCALE = 0.25


@pytest.fixture(scope="module")
def trajectories():
    # enough episodes that every task kind and every GUI action type shows up
    return list(generate_expert_trajectories(45, seed=11, resolutions=RES, scale=SCALE))


def _sim_for(traj) -> tuple[GuiSimulator, Task]:
    w, h = traj.meta["image_size"]
    sim = GuiSimulator(traj.meta["sim_seed"], (w, h), scale=1.0)
    return sim, Task.from_dict(traj.meta["task"])


def _click(xy) -> Action:
    return Action(ActionType.CLICK, point=(float(xy[0]), float(xy[1])))


@pytest.mark.slow
def test_coverage_of_kinds_and_actions(trajectories):
    kinds = {t.meta["task"]["kind"] for t in trajectories}
    assert kinds == set(KINDS)
    types = {s.action.type for t in trajectories for s in t.steps}
    assert types >= {
        ActionType.CLICK,
        ActionType.LONG_PRESS,
        ActionType.INPUT_TEXT,
        ActionType.SCROLL,
        ActionType.NAVIGATE_HOME,
        ActionType.NAVIGATE_BACK,
        ActionType.OPEN_APP,
        ActionType.WAIT,
    }
    for t in trajectories:
        assert t.domain == Domain.GUI and t.source == "gui_sim" and t.steps
        assert all(s.thought == "" and s.depth is None for s in t.steps)


@pytest.mark.slow
def test_expert_trajectories_replay_to_success_with_identical_frames(trajectories):
    for traj in trajectories:
        sim, task = _sim_for(traj)
        obs = sim.reset(task)
        for i, step in enumerate(traj.steps):
            assert not sim.task_success(), f"{traj.episode_id}: done before step {i}"
            assert np.array_equal(obs, step.image), f"{traj.episode_id} step {i}: frame differs on replay"
            assert sim.screen_id == step.meta["screen_id"]
            out = sim.step(step.action)
            assert out.info["screen_id"] == step.meta["next_screen_id"]
            obs = out.screenshot
        assert sim.task_success() and out.done, traj.instruction


def test_generation_is_deterministic_and_seed_dependent(trajectories):
    again = list(generate_expert_trajectories(6, seed=11, resolutions=RES, scale=SCALE))
    for a, b in zip(trajectories[:6], again):
        assert a.instruction == b.instruction and a.meta == b.meta
        assert [s.action for s in a.steps] == [s.action for s in b.steps]
        assert all(
            np.array_equal(x.image, y.image) and x.image.tobytes() == y.image.tobytes()
            for x, y in zip(a.steps, b.steps)
        )
    other = list(generate_expert_trajectories(6, seed=12, resolutions=RES, scale=SCALE))
    assert [t.instruction for t in other] != [t.instruction for t in again]


def test_boxes_points_and_meta(trajectories):
    for traj in trajectories:
        for s in traj.steps:
            w, h = s.image_size
            assert s.image.dtype == np.uint8 and s.image.shape == (h, w, 3)
            assert [w, h] == traj.meta["image_size"]
            a = s.action
            if a.type in (ActionType.CLICK, ActionType.LONG_PRESS, ActionType.INPUT_TEXT, ActionType.SCROLL):
                x0, y0, x1, y1 = s.target_box
                assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h
                assert x0 <= a.point[0] < x1 and y0 <= a.point[1] < y1  # the point lies on its target
            else:
                assert s.target_box is None
            if a.type == ActionType.SCROLL:
                assert a.end_point is not None and a.direction == direction_from_swipe(a.point, a.end_point)
            if a.type in (ActionType.INPUT_TEXT, ActionType.OPEN_APP):
                assert a.text
            assert s.meta["step_instruction"] and "screen_id" in s.meta


def test_every_element_on_visited_screens_lies_inside_the_frame(trajectories):
    for traj in trajectories[:15]:
        sim, task = _sim_for(traj)
        sim.reset(task)
        g = sim.geometry
        for step in traj.steps:
            for e in sim.screen.elements:
                x0, y0, x1, y1 = e.box
                assert 0 <= x0 < x1 <= g.width and 0 <= y0 < y1 <= g.height, (sim.screen_id, e.id, e.box)
            sim.step(step.action)


@pytest.mark.slow
def test_wrong_final_action_does_not_complete_the_task(trajectories):
    for traj in trajectories:
        sim, task = _sim_for(traj)
        sim.reset(task)
        for step in traj.steps[:-1]:
            sim.step(step.action)
        last = traj.steps[-1]
        if last.action.type == ActionType.WAIT:
            # any input lets a load finish (the screen is busy), but backing out cancels the search
            sim.step(Action(ActionType.NAVIGATE_BACK))
            assert not sim.task_success() and sim.screen_id == "Maps/main"
            continue
        before = sim.screenshot().copy()
        # a tap on the status bar hits nothing: no change at all
        out = sim.step(_click((sim.geometry.width / 2, 2)))
        assert out.info["hit"] is None and np.array_equal(out.screenshot, before) and not sim.task_success()
        # a tap on any other interactive element does not finish the task either
        if last.action.type in (ActionType.CLICK, ActionType.LONG_PRESS):
            # (airplane mode really does turn Wi-Fi and Bluetooth off, so it is a right answer there)
            skip = {last.meta["element_id"], "btn:up", "switch:airplane"}
            others = [e for e in sim.screen.elements if e.on_click and e.id not in skip]
            state = sim.world.copy(), list(sim.stack)
            for e in others[:3]:
                sim.step(_click(e.center))
                assert not sim.task_success(), (traj.instruction, e.id)
                sim.world, sim.stack = state[0].copy(), list(state[1])
                sim._refresh()


def _settings_sim() -> GuiSimulator:
    sim = GuiSimulator(5, "720x1280", scale=0.5)
    task = Task(
        "switch",
        "Turn on Wi-Fi",
        "Settings",
        {"switch": "wifi", "on": True},
        {"switches": {"wifi": False, "airplane": False}},
    )
    sim.reset(task)
    return sim


def test_back_home_and_nav_bar():
    sim = _settings_sim()
    assert sim.screen_id == "home/main:0"
    home = sim.screenshot().copy()
    out = sim.step(Action(ActionType.NAVIGATE_BACK))
    assert out.info["screen_id"] == "home/main:0" and np.array_equal(
        out.screenshot, home
    )  # back on the launcher
    sim.step(Action(ActionType.OPEN_APP, text="settings"))  # case-insensitive app names
    assert sim.screen_id == "Settings/main"
    sim.step(_click(sim.screen.find("row:network").center))
    assert sim.screen_id == "Settings/network"
    sim.step(Action(ActionType.NAVIGATE_BACK))
    assert sim.screen_id == "Settings/main"
    sim.step(_click(sim.screen.find("row:display").center))
    sim.step(_click(sim.screen.find("btn:up").center))  # the app bar's up arrow
    assert sim.screen_id == "Settings/main"
    sim.step(_click(sim.screen.find("row:network").center))
    nb = sim.geometry.nav_bar
    sim.step(_click((sim.geometry.width * 0.2, (nb[1] + nb[3]) / 2)))  # the nav bar's back key
    assert sim.screen_id == "Settings/main"
    out = sim.step(Action(ActionType.NAVIGATE_HOME))
    assert out.info["screen_id"] == "home/main:0" and np.array_equal(out.screenshot, home)


def test_toggle_and_status_bar_feedback():
    sim = _settings_sim()
    sim.step(Action(ActionType.OPEN_APP, text="Settings"))
    sim.step(_click(sim.screen.find("row:network").center))
    before = sim.screenshot().copy()
    out = sim.step(_click(sim.screen.find("switch:wifi").center))
    assert sim.world.switches["wifi"] and out.done and out.info["success"]
    assert not np.array_equal(before, out.screenshot)
    sim.step(_click(sim.screen.find("switch:airplane").center))  # airplane mode drops Wi-Fi
    assert sim.world.switches["airplane"] and not sim.world.switches["wifi"] and not sim.task_success()


def test_scroll_follows_content_direction_convention():
    sim = GuiSimulator(3, "1080x1920", scale=0.25)
    sim.reset(Task("open_file", "Open x", "Files", {"file": "none"}))
    sim.step(Action(ActionType.OPEN_APP, text="Files"))
    region = sim.screen.scroll
    x = (region.box[0] + region.box[2]) / 2
    first = next(e.id for e in sim.screen.elements if e.id.startswith("row:file:"))
    top_y = sim.screen.find(first).box[1]
    # finger moves up (start_y > end_y): content direction DOWN, the list moves up
    start, end = (x, region.box[3] - 5), (x, region.box[1] + 40)
    assert direction_from_swipe(start, end) == Direction.DOWN
    sim.step(Action(ActionType.SCROLL, point=start, end_point=end, direction=Direction.DOWN))
    assert sim.scroll_offset("files/main") == pytest.approx(min(start[1] - end[1], region.max_offset))
    moved = sim.screen.find(first)
    assert moved is None or moved.box[1] < top_y
    sim.step(Action(ActionType.SCROLL, direction=Direction.UP))  # direction-only: half a page back
    sim.step(Action(ActionType.SCROLL, direction=Direction.UP))
    assert sim.scroll_offset("files/main") == 0.0
    # a swipe that starts outside the list (on the title bar) scrolls nothing
    out = sim.step(Action(ActionType.SCROLL, point=(x, sim.geometry.content_top + 2), end_point=(x, 0.0)))
    assert out.info["hit"] is None and sim.scroll_offset("files/main") == 0.0


def test_launcher_pages_swipe_left_for_next():
    sim = GuiSimulator(4, "1080x2400", scale=0.25)
    sim.reset(None)
    r = sim.screen.scroll.box
    ym = (r[1] + r[3]) / 2
    sim.step(Action(ActionType.SCROLL, point=(r[2] * 0.8, ym), end_point=(r[2] * 0.2, ym)))
    assert sim.screen_id == "home/main:1"
    assert {e.label for e in sim.screen.elements if e.id.startswith("icon:")} >= set(sim.world.home_pages[1])
    sim.step(Action(ActionType.NAVIGATE_HOME))
    assert sim.screen_id == "home/main:0"


def test_text_entry_keyboard_and_loading():
    sim = GuiSimulator(8, "1080x2400", scale=0.25)
    sim.reset(Task("maps_search", "Search Maps for a cafe", "Maps", {"query": "cafe"}))
    sim.step(Action(ActionType.OPEN_APP, text="Maps"))
    field = sim.screen.find("field:maps/search")
    # input_text on a point that is not a text field types nothing
    out = sim.step(Action(ActionType.INPUT_TEXT, point=(5.0, sim.geometry.height / 2), text="cafe"))
    assert sim.field_text("maps/search") == "" and sim.screen_id == "Maps/main"
    sim.step(_click(field.center))  # focus: keyboard up
    assert sim.focus == "maps/search" and sim.screen.keyboard_box is not None
    sim.step(Action(ActionType.NAVIGATE_BACK))  # back hides the keyboard first
    assert sim.focus is None and sim.screen_id == "Maps/main"
    sim.step(_click(field.center))
    out = sim.step(Action(ActionType.INPUT_TEXT, text="cafe"))  # no point: the focused field, then enter
    assert out.info["screen_id"] == "Maps/loading" and not out.done
    out = sim.step(_click(field.center))  # taps on the loading screen are ignored, the load finishes
    assert out.info["ignored"] and out.info["screen_id"] == "Maps/results:cafe" and out.done
    assert all("cafe" in e.sub for e in sim.screen.elements if e.id.startswith("row:place:"))


def test_invalid_and_unknown_actions_change_nothing():
    sim = GuiSimulator(1, "720x1280", scale=0.5, max_steps=3)
    frame = sim.reset(None).copy()
    out = sim.step(Action(ActionType.TURN_LEFT))
    assert out.info["invalid"] and np.array_equal(out.screenshot, frame)
    out = sim.step(Action(ActionType.OPEN_APP, text="NoSuchApp"))
    assert out.info["ignored"] and np.array_equal(out.screenshot, frame)
    out = sim.step(_click((-50.0, 10_000.0)))  # off-screen
    assert out.info["hit"] is None and np.array_equal(out.screenshot, frame)
    assert out.done  # max_steps=3 exhausted


def test_random_policy_runs_closed_loop():
    rng = np.random.default_rng(0)
    sim = GuiSimulator(2, "1080x2400", scale=0.25, max_steps=40)
    sim.reset(sample_task(rng, sim.world))
    done, n = False, 0
    while not done:
        t = ActionType(int(rng.integers(0, 8)))
        p = (float(rng.uniform(0, sim.geometry.width)), float(rng.uniform(0, sim.geometry.height)))
        q = (float(rng.uniform(0, sim.geometry.width)), float(rng.uniform(0, sim.geometry.height)))
        if t in (ActionType.CLICK, ActionType.LONG_PRESS):
            a = Action(t, point=p)
        elif t == ActionType.INPUT_TEXT:
            a = Action(t, point=p, text="hello")
        elif t == ActionType.SCROLL:
            a = Action(t, point=p, end_point=q)
        elif t == ActionType.OPEN_APP:
            a = Action(t, text="Files")
        else:
            a = Action(t)
        done = sim.step(a).done
        n += 1
        assert sim.screenshot().shape == (sim.geometry.height, sim.geometry.width, 3)
    assert n <= 40


def test_full_resolution_frame():
    sim = GuiSimulator(0, (1080, 2400))
    img = sim.reset(None)
    assert img.shape == (2400, 1080, 3) and img.dtype == np.uint8
    assert not img.flags.writeable
    e = sim.screen.find(f"icon:{sim.world.dock[0]}")
    assert e.box[3] <= sim.geometry.nav_bar[1]


def test_expert_recovers_from_a_foreign_start():
    sim = GuiSimulator(9, "720x1280", scale=0.5)
    task = Task(
        "send_message",
        "Send 'hello' to Bob",
        "Messages",
        {"contact": "Bob", "text": "hello"},
        {"start_app": "Messages", "start_page": ["thread", "Alice"]},
    )
    sim.reset(task)
    assert sim.screen_id == "Messages/thread:Alice"
    expert = ExpertSolver(task)
    for _ in range(20):
        if sim.task_success():
            break
        sim.step(expert.next(sim).action)
    assert ("Bob", "hello") in sim.world.sent and ("Alice", "hello") not in sim.world.sent


def test_bad_config_errors_name_the_field():
    with pytest.raises(ValueError, match="resolution"):
        GuiSimulator(0, "999x1")
    with pytest.raises(ValueError, match="scale"):
        Geometry.create((1080, 2400), scale=0.0)
    with pytest.raises(ValueError, match="max_steps"):
        GuiSimulator(0, max_steps=0)
    with pytest.raises(ValueError, match=r"Task.kind"):
        Task("fly", "x", "Maps")
    with pytest.raises(ValueError, match=r"start_app"):
        GuiSimulator(0, scale=0.25).reset(
            Task("open_file", "x", "Files", {"file": "a"}, {"start_app": "Nope"})
        )
    with pytest.raises(ValueError, match=r"setup.switches"):
        GuiSimulator(0, scale=0.25).reset(
            Task("switch", "x", "Settings", {"switch": "wifi", "on": True}, {"switches": {"warp": True}})
        )
    with pytest.raises(ValueError, match="kinds"):
        sample_task(np.random.default_rng(0), GuiSimulator(0, scale=0.25).world, kinds=("fly",))


def test_replay_reproduces_the_episode(trajectories):
    traj = trajectories[0]
    sim, frames = replay(traj)
    assert sim.task_success() and len(frames) == len(traj)
    assert all(np.array_equal(f, s.image) for f, s in zip(frames[:-1], traj.steps[1:]))
    with pytest.raises(ValueError, match="not a gui_sim trajectory"):
        replay(dataclasses.replace(traj, meta={}))


def test_task_round_trips_through_dict(trajectories):
    for t in trajectories[:10]:
        task = Task.from_dict(t.meta["task"])
        assert dataclasses.asdict(task) == t.meta["task"]


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.integers(0, 999), min_size=1, max_size=5),
    st.lists(st.sampled_from("+-x"), min_size=4, max_size=4),
)
def test_calculator_matches_python_arithmetic(nums, ops):
    expr = str(nums[0]) + "".join(f"{o}{n}" for o, n in zip(ops, nums[1:]))
    want = eval(expr.replace("x", "*"))  # trusted: digits and + - * only
    assert evaluate_expression(expr) == str(want)
    assert evaluate_expression(expr + "+") == "Error" and evaluate_expression("") == "Error"


def test_confirm_dialog_is_modal_and_back_cancels_it():
    sim = GuiSimulator(6, "1080x2400", scale=0.25)
    sim.reset(None)
    sim.step(Action(ActionType.OPEN_APP, text="Files"))
    row = next(e for e in sim.screen.elements if e.id.startswith("row:file:"))
    name = row.id.removeprefix("row:file:")
    sim.step(Action(ActionType.LONG_PRESS, point=row.center))
    assert sim.screen_id == f"Files/select:{name}"
    sim.step(_click(sim.screen.find("btn:delete").center))
    assert sim.screen_id == f"Files/confirm:{name}" and sim.screen.modal
    dialog = sim.screen.find("dialog").box
    behind = next(e for e in sim.screen.elements if e.id.startswith("row:file:") and e.box[3] < dialog[1])
    out = sim.step(_click(behind.center))  # a row under the scrim is not reachable
    assert out.info["hit"] is None and sim.screen_id == f"Files/confirm:{name}"
    sim.step(Action(ActionType.NAVIGATE_BACK))
    assert sim.screen_id == f"Files/select:{name}"
    sim.step(_click(sim.screen.find("btn:delete").center))
    sim.step(_click(sim.screen.find("dialog:cancel").center))
    assert sim.screen_id == f"Files/select:{name}" and name not in sim.world.deleted
    sim.step(_click(sim.screen.find("btn:delete").center))
    sim.step(_click(sim.screen.find("dialog:delete").center))
    assert sim.screen_id == "Files/main" and name in sim.world.deleted and sim.screen.find(row.id) is None
