"""Depth-edge targets (issue #13 §4): the depth-discontinuity sampler yields targets whose neighbourhood spans
the requested depth gap, in the configured share of embodied samples, deterministically, and there a
prediction a few pixels off is stopped by the reward's depth gate θh."""

import dataclasses
import re

import numpy as np
import pytest

from navimaster_jax.actions import ActionType, Domain
from navimaster_jax.data import collect_config
from navimaster_jax.data import embodied_episodes as emb
from navimaster_jax.data.visual_target import collect_visual_target_steps
from navimaster_jax.envs.embodied.camera import CameraConfig
from navimaster_jax.envs.embodied.depth_edges import (
    EdgeQuota,
    EdgeSpec,
    depth_gap_at,
    depth_gap_map,
    edge_target,
)
from navimaster_jax.envs.embodied.scene import SceneConfig, generate_scene
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator, SimConfig
from navimaster_jax.rewards import RewardConfig, RewardTarget, compute_rewards, encode_responses

CAM = CameraConfig(width=64, height=48, hfov_deg=90.0, camera_height=1.25, base_pitch_deg=25.0)
GAP, RADIUS = 1.0, 3


@pytest.fixture(scope="module")
def sim():
    return ProceduralSimulator(SimConfig(camera=CAM, scene=SceneConfig(rows=1, cols=2)))


def _cfg(fraction, **kw):
    return emb.EpisodeConfig(
        min_geodesic=1.5, depth_edge_fraction=fraction, depth_edge_gap=GAP, depth_edge_radius=RADIUS, **kw
    )


def _affordances(sim, cfg, n, seed=0):
    """n affordance samples as the collection sources draw them (a fresh rng per episode, scenes retried)."""
    out, index = [], 0
    while len(out) < n:
        scene = generate_scene(seed * 1000 + index // 2, sim.config.scene)
        try:
            out.append(emb.affordance_trajectory(sim, scene, np.random.default_rng([seed, index]), cfg, "a"))
        except emb.EpisodeSamplingError:
            pass
        index += 1
    return [t.steps[0] for t in out]


# ---- the measure and the sampler on synthetic depth ------------------------------------------------------


def test_depth_gap_map_matches_brute_force():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0, 6, size=(9, 13)).astype(np.float32)
    for r in (1, 2, 3):
        gaps = depth_gap_map(depth, r)
        for y in range(9):
            for x in range(13):
                near = [
                    abs(depth[j, i] - depth[y, x])
                    for j in range(9)
                    for i in range(13)
                    if (j - y) ** 2 + (i - x) ** 2 <= r * r
                ]
                assert gaps[y, x] == pytest.approx(max(near))
                assert depth_gap_at(depth, (x + 0.7, y + 0.2), r) == pytest.approx(max(near))


def test_edge_target_is_the_nearest_candidate_spanning_the_gap():
    depth = np.full((20, 30), 2.0, np.float32)
    depth[:, 18:] = 6.0  # a doorway: the far room starts at column 18
    target = edge_target(depth, np.ones_like(depth, bool), (2.0, 10.5), gap=3.0, radius=3)
    assert target == (15.0, 10.0)  # the near side, 3 px from the edge, nearest the anchor
    assert depth_gap_at(depth, target, 3) >= 3.0 and depth_gap_at(depth, (14.0, 10.0), 3) < 3.0
    far_side = np.zeros_like(depth, bool)
    far_side[:, 18:] = True
    assert edge_target(depth, far_side, (2.0, 10.5), gap=3.0, radius=3) == (18.0, 10.0)
    assert edge_target(depth, np.ones_like(depth, bool), (2.0, 10.5), gap=4.5, radius=3) is None


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.3, 0.5, 1.0])
def test_quota_honours_the_fraction_and_carries_misses(fraction):
    hits = []
    for seed in range(400):
        q = EdgeQuota(fraction, np.random.default_rng(seed))
        for _ in range(3):
            q.record(q.want())
        assert q.hits in (np.floor(3 * fraction), np.ceil(3 * fraction))
        hits.append(q.hits / 3)
    assert np.mean(hits) == pytest.approx(fraction, abs=0.05)
    q = EdgeQuota(0.5, np.random.default_rng(0))
    wanted = q.want()
    q.record(False)  # a chance that found no edge: the next one still wants it
    assert not wanted or q.want()


# ---- rendered embodied samples ---------------------------------------------------------------------------


@pytest.mark.slow
def test_affordance_targets_span_the_gap_in_the_configured_share(sim):
    steps = _affordances(sim, _cfg(0.5), 24)
    edge = [s for s in steps if s.meta.get("depth_edge")]
    for s in edge:
        assert depth_gap_at(s.depth, s.action.point, RADIUS) >= GAP
        assert s.target_mask[int(s.action.point[1]), int(s.action.point[0])]  # still a correct answer
    assert len(edge) / len(steps) == pytest.approx(0.5, abs=0.25)
    every = _affordances(sim, _cfg(1.0), 4)
    assert all(
        s.meta.get("depth_edge") and depth_gap_at(s.depth, s.action.point, RADIUS) >= GAP for s in every
    )
    # Off: no edge targets, and exactly the samples of the default config (no rng drawn).
    off = _affordances(sim, _cfg(0.0), 4)
    default = _affordances(sim, emb.EpisodeConfig(min_geodesic=1.5), 4)
    assert not any(s.meta.get("depth_edge") for s in off)
    assert [s.action.point for s in off] == [s.action.point for s in default]


@pytest.mark.slow
def test_deterministic_by_seed(sim):
    a, b = (_affordances(sim, _cfg(0.5), 4, seed=3) for _ in range(2))
    assert [(s.action.point, s.meta.get("depth_edge")) for s in a] == [
        (s.action.point, s.meta.get("depth_edge")) for s in b
    ]
    assert all(np.array_equal(x.depth, y.depth) for x, y in zip(a, b))


@pytest.mark.slow
def test_waypoint_moveto_edges_span_the_gap_and_keep_the_goal(sim):
    cfg, flagged, moves = _cfg(1.0), 0, 0
    for seed in (1, 2, 3):  # seeds 1-3 hold waypoint episodes with 4-8 moveto steps
        scene = generate_scene(seed, sim.config.scene)
        try:
            traj = emb.waypoint_trajectory(sim, scene, np.random.default_rng(seed), cfg, "wp")
        except emb.EpisodeSamplingError:
            continue
        end = np.array([sim.pose.x, sim.pose.z])
        assert sim.geodesic_distance(end, traj.meta["goal_view_points"][1]) < 0.3
        move = [s for s in traj.steps if s.action.type == ActionType.MOVETO]
        assert not move[-1].meta.get("depth_edge")  # the last waypoint is never moved
        for s in move:
            if s.meta.get("depth_edge"):
                assert depth_gap_at(s.depth, s.action.point, RADIUS) >= GAP
                flagged += 1
        moves += len(move)
    assert 0 < flagged < moves


def test_gate_blocks_a_prediction_a_few_pixels_off_an_edge_target(sim):
    (step,) = _affordances(sim, _cfg(1.0), 1, seed=5)
    x, y = (int(v) for v in step.action.point)
    h, w = step.depth.shape
    # The pixel within RADIUS px whose depth differs most from the target's: it exists by construction.
    offsets = [(dx, dy) for dx in range(-RADIUS, RADIUS + 1) for dy in range(-RADIUS, RADIUS + 1)]
    offsets = [(dx, dy) for dx, dy in offsets if dx * dx + dy * dy <= RADIUS**2]
    offsets = [(dx, dy) for dx, dy in offsets if 0 <= x + dx < w and 0 <= y + dy < h]
    dx, dy = max(offsets, key=lambda o: abs(step.depth[y + o[1], x + o[0]] - step.depth[y, x]))
    answer = f'[{{"action": "moveto", "point": [{x + dx}, {y + dy}]}}]'
    text = f"<think>the target is there</think> <answer>{answer}</answer>"
    target = RewardTarget(step.action, (w, h), Domain.EMBODIED, step.depth)
    inputs, _ = encode_responses([[text]], [target])
    gated = compute_rewards(inputs, RewardConfig(theta_h=1.0))[1]
    open_ = compute_rewards(inputs, RewardConfig(theta_h=None))[1]
    assert float(gated["grounding"][0, 0]) == 0.0 and float(gated["depth_gate_blocked"][0, 0]) == 1.0
    assert float(open_["grounding"][0, 0]) > 0.9 and float(open_["depth_gate_blocked"][0, 0]) == 0.0


# ---- bad settings ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("depth_edge_fraction", 1.5),
        ("depth_edge_fraction", -0.1),
        ("depth_edge_fraction", float("nan")),
        ("depth_edge_gap", 0.0),
        ("depth_edge_gap", float("inf")),
        ("depth_edge_radius", 0),
        ("depth_edge_radius", 2.5),
        ("depth_edge_max_shift", -1.0),
    ],
)
def test_bad_settings_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=re.escape(f"EpisodeConfig.{field}")):
        emb.EpisodeConfig(**{field: value})
    with pytest.raises(ValueError, match=re.escape(f"config.embodied.episode.{field}")):
        collect_config.validate({"embodied": {"episode": {field: value}}})


def test_settings_reach_the_sampler_and_need_an_rng(sim):  # the check comes before any step
    e = collect_config.validate({"embodied": {"episode": {"depth_edge_fraction": 0.4}}}).embodied
    assert e.episode_config().depth_edges == EdgeSpec(0.4, 1.0, 4, 0.75)
    assert dataclasses.replace(e.episode_config(), depth_edge_fraction=0.0).depth_edges is None
    with pytest.raises(ValueError, match="rng"):
        collect_visual_target_steps(sim, np.zeros((2, 2)), depth_edges=EdgeSpec(0.5, 1.0, 4, 0.75))
