"""The online environment protocol (envs/protocol.py, data/online_envs.py) and the group batch (envs/batch.py):
identical copies, the expert from the current state in both domains (checked against `solve` and Algorithm 1),
wasted turns, exact state keys, dead ends, the batch's live mask and turn limit, and bad input."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
from toy import one_room_scene

from navimaster_jax.actions import Action, ActionType, Direction, Domain
from navimaster_jax.data import embodied_episodes as emb
from navimaster_jax.data import prompts
from navimaster_jax.data.online_envs import ObjectNavEnv
from navimaster_jax.envs.batch import EnvBatch
from navimaster_jax.envs.embodied.camera import CameraConfig
from navimaster_jax.envs.embodied.scene import Category, SceneConfig, generate_scene
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator, SimConfig
from navimaster_jax.envs.gui import KINDS, GuiSimulator, Task, sample_task, solve
from navimaster_jax.envs.protocol import (
    INVALID_OFF_IMAGE,
    INVALID_REFUSED,
    INVALID_UNPARSED,
    INVALID_WRONG_DOMAIN,
    Env,
    GuiEnv,
)
from navimaster_jax.online_advantages import (
    OnlineAdvantageConfig,
    compute_online_advantages,
    state_ids_from_keys,
)

SEED = 3
RES, SCALE = (720, 1280), 0.2  # 144x256 screenshots
CAM = CameraConfig(width=64, height=48, hfov_deg=90.0, camera_height=1.25, base_pitch_deg=25.0)
SIM = SimConfig(camera=CAM, scene=SceneConfig(rows=1, cols=2))


def _task(kind: str, p_start_in_app: float = 0.0) -> Task:
    world = GuiSimulator(SEED, RES, SCALE).world
    return sample_task(np.random.default_rng(1), world, (kind,), p_start_in_app)


def _gui(max_steps: int = 30) -> GuiEnv:
    return GuiEnv(RES, SCALE, max_steps=max_steps)


def _run_expert(env, limit: int = 60) -> tuple[list[Action], dict]:
    actions, info = [], {}
    while not env.done and len(actions) < limit:
        advice = env.expert_action()
        assert advice.action is not None, advice.dead_end
        actions.append(advice.action)
        _, _, info = env.step(advice.action)
    return actions, info


# ---- GUI ------------------------------------------------------------------------------------------------


def test_the_adapters_satisfy_the_protocol():
    assert isinstance(_gui(), Env) and isinstance(ObjectNavEnv(SIM), Env)


def test_gui_copies_start_identical():
    task = _task("send_message", p_start_in_app=1.0)
    batch = EnvBatch.of(_gui, 3, max_turns=10)
    obs = batch.reset(task, SEED)
    assert (
        all(np.array_equal(o.image, obs[0].image) for o in obs)
        and obs[0].image.shape == (256, 144, 3)
        and obs[0].image.dtype == np.uint8
    )
    assert len({e.state_key() for e in batch.envs}) == 1
    assert all(o.instruction == task.instruction and o.domain is Domain.GUI and o.task == "gui" for o in obs)
    assert obs[0].history == () and obs[0].turn == 0 and obs[0].depth is None and batch.live.all()


def test_gui_expert_matches_solve_and_completes_every_kind():
    """From each state the env's expert gives exactly the action `solve` (the offline expert) took there."""
    for kind in KINDS:
        task = _task(kind, p_start_in_app=1.0)
        ref, _ = solve(GuiSimulator(SEED, RES, SCALE), task)
        env = _gui()
        env.reset(task, SEED)
        actions, info = _run_expert(env)
        assert actions == [s.action for s in ref], kind
        assert info["success"] and env.done and not info["truncated"] and info["turn"] == len(ref)


def test_gui_expert_advice_carries_the_target_box():
    env = _gui()
    env.reset(_task("switch"), SEED)
    advice = env.expert_action()
    assert advice.action.type is ActionType.CLICK and advice.dead_end is None and advice.instruction
    x0, y0, x1, y1 = advice.target_box
    assert x0 <= advice.action.point[0] <= x1 and y0 <= advice.action.point[1] <= y1


def test_gui_invalid_actions_waste_a_turn_and_leave_the_state():
    task = _task("maps_search")
    env = _gui(max_steps=20)
    env.reset(task, SEED)
    while env.simulator.loading is None:  # drive to the loading screen, which any executed action ends
        env.step(env.expert_action().action)
    key, frame, turn, hist = env.state_key(), env.observe().image, env.turns, env.observe().history
    w, h = env.observe().image_size
    bad = [
        (None, INVALID_UNPARSED),
        (Action(ActionType.TURN_LEFT), INVALID_WRONG_DOMAIN),
        (Action(ActionType.MOVETO, point=(5.0, 5.0)), INVALID_WRONG_DOMAIN),
        (Action(ActionType.CLICK, point=(float(w), 10.0)), INVALID_OFF_IMAGE),
        (Action(ActionType.LONG_PRESS, point=(-0.5, 10.0)), INVALID_OFF_IMAGE),
        (Action(ActionType.SCROLL, point=(100.0, 300.0), end_point=(100.0, float(h) + 3)), INVALID_OFF_IMAGE),
    ]
    for k, (action, reason) in enumerate(bad):
        obs, done, info = env.step(action, thought="t")
        assert info["invalid"] == reason and env.turns == turn + k + 1 == info["turn"] == obs.turn
        assert env.state_key() == key and np.array_equal(obs.image, frame) and obs.history == hist
        assert env.simulator.loading is not None and not done
    env.step(Action(ActionType.WAIT))  # a real action: the load finishes
    assert env.simulator.loading is None and env.state_key() != key


def test_gui_turn_budget_counts_wasted_turns():
    env = _gui(max_steps=3)
    env.reset(_task("switch"), SEED)
    infos = [env.step(None)[2] for _ in range(3)]
    assert env.done and infos[-1]["truncated"] and not infos[-1]["success"] and not infos[1]["truncated"]
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(Action(ActionType.WAIT))
    with pytest.raises(RuntimeError, match="episode is over"):
        env.expert_action()


def test_gui_replans_after_a_non_expert_action():
    task = _task("switch")
    env = _gui()
    env.reset(task, SEED)
    first, key = env.expert_action().action, env.state_key()
    env.step(Action(ActionType.OPEN_APP, text="Calculator"), thought="wrong app")
    assert env.state_key() != key
    assert env.expert_action().action == Action(ActionType.NAVIGATE_HOME) != first
    actions, info = _run_expert(env)
    assert info["success"] and actions[0].type is ActionType.NAVIGATE_HOME
    hist = env.observe().history
    assert hist[0] == ("wrong app", Action(ActionType.OPEN_APP, text="Calculator"))
    assert len(hist) == 1 + len(actions)


def test_gui_state_key_is_exact():
    """A revisited state has the same key; any change of screen, scroll, text or world data changes it."""
    env = _gui()
    env.reset(_task("switch"), SEED)
    home = env.state_key()
    env.step(Action(ActionType.OPEN_APP, text="Settings"))
    settings = env.state_key()
    env.step(Action(ActionType.NAVIGATE_HOME))
    assert env.state_key() == home != settings
    env.step(Action(ActionType.SCROLL, direction=Direction.RIGHT))  # the launcher's next page
    assert env.state_key() != home
    env.step(Action(ActionType.SCROLL, direction=Direction.LEFT))
    assert env.state_key() == home
    sw = next(iter(env.simulator.world.switches))
    env.simulator.world.switches[sw] ^= True  # world data only: the screen part of the key is unchanged
    assert env.state_key()[:-1] == home[:-1] and env.state_key() != home
    env.simulator.world.switches[sw] ^= True
    assert env.state_key() == home
    other = _gui()  # another instance (and a fresh phone) reaches the same key
    other.reset(_task("switch"), SEED)
    assert other.state_key() == home


def test_gui_dead_end_is_reported():
    task = Task("open_file", "Open ghost.pdf", "Files", {"file": "ghost.pdf"}, {"start_app": "Files"})
    env = _gui()
    env.reset(task, SEED)
    advice = env.expert_action()
    assert advice.action is None and "ghost.pdf" in advice.dead_end and "not on screen" in advice.dead_end


def test_observation_to_sample_builds_the_prompt():
    env = _gui()
    env.reset(_task("switch"), SEED)
    a = env.expert_action()
    env.step(a.action, thought="open settings")
    obs = env.observe()
    sample = obs.to_sample(env.expert_action().action, source="gui_online", episode_id="e0")
    assert sample.step_index == 1 and sample.domain is Domain.GUI
    assert sample.history == [("open settings", a.action)]
    text = prompts.prompt_text(sample)
    assert obs.instruction in text and "Step 1: open settings Action:" in text


def test_wrong_inputs_name_the_field():
    gui, nav = _gui(), ObjectNavEnv(SIM)
    ep = emb.ObjectNavEpisode(7, (1.0, 1.0, 0.0), Category.BED, [0], np.zeros((1, 2)), 1.0)
    with pytest.raises(ValueError, match=r"envs\.gui\.Task"):
        gui.reset(ep, 7)
    with pytest.raises(ValueError, match="ObjectNavEpisode"):
        nav.reset(_task("switch"), SEED)
    with pytest.raises(ValueError, match="scene_seed 7"):
        nav.reset(ep, 8)
    with pytest.raises(ValueError, match="seed must be an int"):
        gui.reset(_task("switch"), "3")
    with pytest.raises(ValueError, match="max_steps"):
        GuiEnv(max_steps=0)
    with pytest.raises(ValueError, match="success_radius"):
        ObjectNavEnv(SIM, success_radius=0.0)
    with pytest.raises(RuntimeError, match="before reset"):
        gui.observe()


# ---- embodied -------------------------------------------------------------------------------------------

# The 6 m room of tests/test_eval_objectnav.py: the bed at (3, 5); its view points a disc around (3.05, 3.05)
# on the 0.1 m grid, straight ahead (+z) of the start.
START = (3.05, 1.05)
VIEW_POINTS = np.array([(3.05 + 0.1 * i, 3.05 + 0.1 * j) for i in (-1, 0, 1) for j in (-1, 0, 1)])


@pytest.fixture(scope="module")
def room():
    return one_room_scene()


def _room_env(room, **kw) -> ObjectNavEnv:
    return ObjectNavEnv(SimConfig(camera=CAM), scene_fn=lambda seed: room, **kw)


ROOM_EP = emb.ObjectNavEpisode(-1, (*START, 0.0), Category.BED, [4], VIEW_POINTS, 1.9)


def test_embodied_copies_start_identical(room):
    batch = EnvBatch.of(lambda: _room_env(room), 2, max_turns=5)
    obs = batch.reset(ROOM_EP, -1)
    assert np.array_equal(obs[0].image, obs[1].image) and np.array_equal(obs[0].depth, obs[1].depth)
    assert (
        obs[0].image.shape == (48, 64, 3)
        and obs[0].image.dtype == np.uint8
        and obs[0].depth.shape == (48, 64)
    )
    assert obs[0].domain is Domain.EMBODIED and obs[0].task == "navigation"
    assert obs[0].instruction == "Find the bed." and batch.envs[0].state_key() == batch.envs[1].state_key()


def test_embodied_expert_walks_to_the_goal_and_stops(room):
    env = _room_env(room)
    env.reset(ROOM_EP, -1)
    actions, info = _run_expert(env)
    assert [a.type for a in actions] == [ActionType.MOVETO, ActionType.MOVETO, ActionType.STOP]
    assert info["success"] and info["stopped"] and info["distance_to_goal"] < 0.1
    assert 1.8 < info["path_length"] < 2.2 and not info["truncated"]


def test_embodied_invalid_actions_waste_a_turn(room, monkeypatch):
    env = _room_env(room, max_steps=6)
    env.reset(ROOM_EP, -1)
    key, pose = env.state_key(), env.simulator.pose
    bad = [
        (None, INVALID_UNPARSED),
        (Action(ActionType.CLICK, point=(3.0, 3.0)), INVALID_WRONG_DOMAIN),
        (Action(ActionType.NAVIGATE_BACK), INVALID_WRONG_DOMAIN),
        (Action(ActionType.MOVETO, point=(64.0, 10.0)), INVALID_OFF_IMAGE),
        (Action(ActionType.MOVETO, point=(10.0, -1.0)), INVALID_OFF_IMAGE),
    ]
    for k, (action, reason) in enumerate(bad):
        obs, done, info = env.step(action)
        assert info["invalid"] == reason and info["turn"] == k + 1 and not done
        assert env.state_key() == key and env.simulator.pose == pose and obs.history == ()

    def refuse(action):
        raise ValueError("moveto: pixel has no depth")

    monkeypatch.setattr(env.simulator, "step", refuse)
    obs, done, info = env.step(Action(ActionType.MOVETO, point=(30.0, 30.0)))
    assert info["invalid"] == INVALID_REFUSED and "no depth" in info["invalid_detail"]
    assert done and info["truncated"] and not info["stopped"] and env.state_key() == key


def test_embodied_state_key_quantises_the_pose(room):
    env = _room_env(room)
    env.reset(ROOM_EP, -1)
    k0 = env.state_key()
    assert k0 == ("embodied", -1, 10, 30, 0, 25)  # row = z/0.1, col = x/0.1, heading 0 (+z), base pitch 25°
    env.step(Action(ActionType.TURN_LEFT))
    assert env.state_key() == ("embodied", -1, 10, 30, 3, 25)
    env.step(Action(ActionType.TURN_RIGHT))
    assert env.state_key() == k0
    env.step(Action(ActionType.LOOK_DOWN))
    assert env.state_key() == ("embodied", -1, 10, 30, 0, 55)
    for _ in range(4):
        env.step(Action(ActionType.TURN_RIGHT))
    assert env.state_key() == ("embodied", -1, 10, 30, 0, 55)


def test_embodied_replans_after_non_expert_actions(room):
    # 2.5 m from the goal: Algorithm 1's first waypoint lies 1.25 m ahead, above the image at 85° pitch
    ep = emb.ObjectNavEpisode(-1, (3.05, 0.45, 0.0), Category.BED, [4], VIEW_POINTS, 2.5)
    env = _room_env(room)
    env.reset(ep, -1)
    key = env.state_key()
    env.step(Action(ActionType.TURN_AROUND))
    assert env.state_key() != key
    assert env.expert_action().action == Action(ActionType.TURN_AROUND)  # the goal is behind now
    env.step(Action(ActionType.TURN_AROUND))
    env.step(Action(ActionType.LOOK_DOWN))
    env.step(Action(ActionType.LOOK_DOWN))  # 85°: the waypoint is above the image, Algorithm 1 fails
    advice = env.expert_action()
    assert advice.action.type is ActionType.MOVETO and advice.instruction.startswith("recovery")
    actions, info = _run_expert(env)
    assert info["success"] and actions[-1].type is ActionType.STOP
    assert env.simulator.pose.pitch == pytest.approx(math.radians(25.0))  # the moveto reset the pitch


class _HabitatLike:
    """A simulator as ObjectNavEnv sees Habitat through envs/embodied/habitat.HabitatSimulator: the Simulator
    protocol plus base_pose, pose, done, camera and distance_traveled; no scene, no grid, frames without
    instance or category maps (−1: Habitat without category_of); a copy keeps its own pose (as the adapter
    re-applies its pose at every observation). Backed by a ProceduralSimulator of one room."""

    def __init__(self, room):
        self._inner, self._room, self.camera = ProceduralSimulator(SimConfig(camera=CAM)), room, CAM

    def __copy__(self):
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__, _inner=copy.copy(self._inner))
        return new

    def reset(self, scene, pose):
        assert scene is None  # the simulator's own scene
        return self._blank(self._inner.reset(self._room, pose))

    def observe(self):
        return self._blank(self._inner.observe())

    def step(self, action):
        return self._blank(self._inner.step(action))

    def geodesic_distance(self, a, b):
        return self._inner.geodesic_distance(a, b)

    def shortest_path(self, a, b):
        return self._inner.shortest_path(a, b)

    def base_pose(self, x, z, yaw):
        return self._inner.base_pose(x, z, yaw)

    pose = property(lambda self: self._inner.pose)
    done = property(lambda self: self._inner.done)
    distance_traveled = property(lambda self: self._inner.distance_traveled)

    @staticmethod
    def _blank(obs):
        return obs._replace(instance=np.full_like(obs.instance, -1), category=np.full_like(obs.category, -1))


def test_a_simulator_without_our_scene_runs_the_same_episodes(room):
    """ObjectNavEnv over a protocol-only simulator (the Habitat adapter's interface: no scene, grid or
    category maps; the goal objects' centres from the episode) gives the procedural env's state keys and
    distances, its expert walks to the goal and stops with the same actions, and recovers after looking
    down twice (the floor judged by depth alone); an episode without object centres is refused there."""
    ep = dataclasses.replace(ROOM_EP, object_centers=np.asarray(room.center)[[4]])
    np.testing.assert_allclose(
        emb.episode_from_meta(ep.to_meta()).object_centers, ep.object_centers, atol=1e-4
    )
    assert emb.episode_from_meta(ROOM_EP.to_meta()).object_centers is None
    ours, other = _room_env(room), ObjectNavEnv(SimConfig(camera=CAM), simulator=_HabitatLike(room))
    for env in (ours, other):
        env.reset(ep, -1)
    assert other.state_key() == ours.state_key() == ("embodied", -1, 10, 30, 0, 25)
    assert other.distance_to_goal() == pytest.approx(ours.distance_to_goal())
    want, info_ours = _run_expert(ours)
    got, info = _run_expert(other)
    assert got == want and info["success"] and info["path_length"] == pytest.approx(info_ours["path_length"])
    other.reset(dataclasses.replace(ep, start=(3.05, 0.45, 0.0)), -1)
    for a in (ActionType.LOOK_DOWN, ActionType.LOOK_DOWN):  # 85°: Algorithm 1 fails, the recovery walks
        other.step(Action(a))
    advice = other.expert_action()
    assert advice.action.type is ActionType.MOVETO and advice.instruction.startswith("recovery")
    _, info = _run_expert(other)
    assert info["success"]
    with pytest.raises(ValueError, match="object_centers is None"):
        other.reset(ROOM_EP, -1)


@pytest.fixture(scope="module")
def generated():
    sim = ProceduralSimulator(SIM)
    cfg = emb.EpisodeConfig(min_geodesic=1.5)
    scene = generate_scene(5, SIM.scene)
    sim.load_scene(scene)
    ep = emb.sample_objectnav(sim, scene, np.random.default_rng(0), cfg)
    traj = emb.objectnav_trajectory(sim, ep, cfg, "e0")
    return ep, cfg, traj


def test_embodied_expert_on_a_generated_scene_starts_as_algorithm_1(generated):
    ep, cfg, traj = generated
    env = ObjectNavEnv(SIM, episode=cfg)
    env.reset(ep, ep.scene_seed)
    assert np.array_equal(env.observe().image, traj.steps[0].image)
    plan = [s.action for s in traj.steps]
    n_view = next(i for i, a in enumerate(plan) if a.type is ActionType.MOVETO)
    actions, info = _run_expert(env)
    # up to and including the first moveto the waypoints are the same as the offline run's, so the actions are
    assert actions[: n_view + 1] == plan[: n_view + 1]
    assert info["success"] and abs(len(actions) - len(plan)) <= 2
    env.reset(ep, ep.scene_seed)
    for a in (ActionType.TURN_AROUND, ActionType.LOOK_DOWN, ActionType.LOOK_DOWN):
        env.step(Action(a))
    _, info = _run_expert(env)
    assert info["success"] and info["distance_to_goal"] < 0.3


# ---- the batch ------------------------------------------------------------------------------------------


def test_batch_masks_ended_episodes_and_stops_at_max_turns():
    task = _task("switch")
    batch = EnvBatch.of(_gui, 3, max_turns=6)
    batch.reset(task, SEED)
    n_expert = len(solve(GuiSimulator(SEED, RES, SCALE), task)[0])
    assert n_expert < 6
    steps = []
    while batch.live.any():
        advice = batch.expert_actions()
        assert [a is None for a in advice] == (~batch.live).tolist()
        # episode 0 follows the expert; 1 never parses; 2 wastes its first turn, then follows the expert
        acts = [
            advice[0].action if advice[0] else Action(ActionType.WAIT),  # ignored once episode 0 ended
            None,
            advice[2].action if batch.turn > 0 and advice[2] else None,
        ]
        steps.append(batch.step(acts))
    mask = batch.turn_mask()
    assert mask.sum(1).tolist() == [n_expert, 6, n_expert + 1] and batch.turn == 6
    assert all(mask[i, : mask[i].sum()].all() for i in range(3))  # each row is a prefix
    end0 = steps[n_expert - 1]
    assert end0.done.tolist() == [True, False, False] and end0.infos[0]["success"]
    after = steps[n_expert]
    assert not after.stepped[0] and after.infos[0] is None and after.stepped[1]
    last = steps[-1]
    assert last.infos[1]["truncated"] and not last.infos[1]["success"] and not last.live.any()
    assert [len(k) for k in batch.state_keys] == mask.sum(1).tolist()
    with pytest.raises(RuntimeError, match="no live episode"):
        batch.step([None] * 3)
    ids = state_ids_from_keys(batch.state_keys, 6)
    assert (ids[:, 0] == ids[0, 0]).all() and (ids[1] == ids[1, 0]).all() and (ids[~mask] == -1).all()
    assert ids[2, 1] == ids[0, 0]  # episode 2 acted twice from the start state
    rewards = mask.astype(np.float32) * np.array([[1.0], [0.0], [0.5]], np.float32)
    adv = np.asarray(compute_online_advantages(rewards, mask, ids, OnlineAdvantageConfig(mode="gigpo")))
    assert adv.shape == (3, 6) and (adv[~mask] == 0).all() and adv[0, 0] > 0 > adv[1, 0]


def test_batch_rejects_bad_input(room):
    with pytest.raises(ValueError, match="envs is empty"):
        EnvBatch([], 3)
    env = _gui()
    with pytest.raises(ValueError, match="twice"):
        EnvBatch([env, env], 3)
    with pytest.raises(ValueError, match="mixes domains"):
        EnvBatch([_gui(), _room_env(room)], 3)
    with pytest.raises(ValueError, match="max_turns"):
        EnvBatch([_gui()], 0)
    with pytest.raises(ValueError, match="is not an Env"):
        EnvBatch([object()], 2)
    batch = EnvBatch.of(_gui, 2, 3)
    batch.reset(_task("switch"), SEED)
    with pytest.raises(ValueError, match="G=2"):
        batch.step([None])
