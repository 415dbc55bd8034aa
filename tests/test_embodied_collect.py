"""The collection driver: a tiny config runs, resumes without duplicates, and rejects bad configs."""

import importlib.util
import pathlib

import pytest

from navimaster_jax.data import collect as col
from navimaster_jax.data import collect_config
from navimaster_jax.data import dataset as ds
from navimaster_jax.envs.embodied.scene import SceneConfig, generate_scene

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _tiny(n=2, **sources):
    return {
        "seed": 3,
        "sources": sources or {"embodied_objectnav": n, "embodied_waypoints": 1, "embodied_affordance": n},
        "embodied": {
            "camera": {"width": 64, "height": 48, "hfov_deg": 90.0},
            "scene": {"rows": 1, "cols": 2},
            "episode": {"min_geodesic": 1.5},
            "episodes_per_scene": 2,
        },
    }


@pytest.mark.slow
def test_collect_runs_and_resumes(tmp_path, capsys):
    out = tmp_path / "emb"
    s1 = col.collect(_tiny(2), str(out), progress=True)
    assert s1.written == {"embodied_objectnav": 2, "embodied_waypoints": 1, "embodied_affordance": 2}
    assert "moveto" in capsys.readouterr().out  # the action table is printed
    trajs = list(ds.read_dataset(out))
    assert len(trajs) == 5
    assert {t.source for t in trajs} == {"embodied_sim", "embodied_affordance"}
    for t in trajs:
        assert t.steps[-1].action.type.name in ("STOP", "MOVETO")
        assert all(s.depth is not None and "pose" in s.meta for s in t.steps)
        assert "scene_seed" in t.meta and "target_category" in t.meta
    # The stored configs regenerate the very scene the episode was collected in.
    on = next(t for t in trajs if t.meta["task"] == "objectnav")
    regen = generate_scene(on.meta["scene_seed"], SceneConfig(**on.meta["scene_config"]))
    assert regen.num_boxes > 0 and on.meta["instance_ids"][0] in regen.object_ids()
    aff = [t for t in trajs if t.source == "embodied_affordance"]
    assert all(t.steps[0].target_mask is not None for t in aff)
    steps_before = sum(len(t) for t in trajs)
    assert sum(s1.by_action.values()) == steps_before

    # Same config again: nothing new. A bigger count: only the missing episodes, and identical old ones.
    assert col.collect(_tiny(2), str(out), progress=False).written == {}
    s3 = col.collect(_tiny(3), str(out), progress=False)
    assert s3.written == {"embodied_objectnav": 1, "embodied_affordance": 1}
    keys = [(t.source, t.episode_id) for t in ds.read_dataset(out, load_images=False)]
    assert len(keys) == len(set(keys)) == 7
    # Determinism: a fresh directory collects the same episodes.
    fresh = tmp_path / "again"
    col.collect(_tiny(1, embodied_affordance=1), str(fresh), progress=False)
    (a,) = ds.read_dataset(fresh)
    b = next(t for t in ds.read_dataset(out) if t.episode_id == a.episode_id)
    assert a.instruction == b.instruction and a.steps[0].action == b.steps[0].action


def test_registration_is_one_line(tmp_path):
    import numpy as np

    from navimaster_jax.actions import Action, ActionType, Domain
    from navimaster_jax.data.trajectory import Step, Trajectory

    def toy(config, seed, start):
        i = start
        while True:
            step = Step(image=np.zeros((4, 4, 3), np.uint8), action=Action(ActionType.NAVIGATE_HOME))
            yield Trajectory("home", Domain.GUI, [step], "toy", col.episode_id("toy", i))
            i += 1

    col.SOURCES["toy"] = toy
    try:
        s = col.collect({"sources": {"toy": 3}}, str(tmp_path), progress=False)
        assert s.written == {"toy": 3} and s.by_action == {"navigate_home": 3}
        assert col.collect({"sources": {"toy": 4}}, str(tmp_path), progress=False).written == {"toy": 1}
    finally:
        del col.SOURCES["toy"]


def test_bad_configs(tmp_path):
    with pytest.raises(ValueError, match=r"config\.sources\.nope: unknown field"):
        col.collect({"sources": {"nope": 1}}, str(tmp_path))
    assert not (tmp_path / "trajectories.jsonl").exists()  # refused before any work
    bad = _tiny(1)
    bad["embodied"]["camera"]["hfov"] = 90
    with pytest.raises(ValueError, match=r"config\.embodied\.camera\.hfov: unknown field; did you mean 'h"):
        col.embodied_settings(bad)
    with pytest.raises(ValueError, match=r"config\.embodied\.camera\.hfov: unknown field"):
        col.collect(bad, str(tmp_path / "b"), progress=False)
    bad = _tiny(1)
    bad["embodied"]["camera"]["width"] = 0
    with pytest.raises(ValueError, match=r"config\.embodied\.camera: .*width=0"):
        col.embodied_settings(bad)
    bad = _tiny(1)
    bad["embodied"]["episodes_per_scene"] = 0
    with pytest.raises(ValueError, match=r"config\.embodied\.episodes_per_scene must be ≥ 1, got 0"):
        col.collect(bad, str(tmp_path / "c"), progress=False)
    with pytest.raises(ValueError, match="no 'embodied' block"):
        col.embodied_settings({"sources": {}})


def test_quick_config_parses():
    spec = importlib.util.spec_from_file_location("collect_cfg", ROOT / "configs" / "collect.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    quick = mod.get_config("quick")
    sim, _epi, _per_scene, _attempts = col.embodied_settings(quick)
    assert sim.camera.width == 320 and set(quick.sources) == {
        "embodied_objectnav",
        "embodied_waypoints",
        "embodied_affordance",
        "gui_sim",
        "gui_odyssey",
        "android_control",
    }
    assert set(quick.sources) <= set(col.SOURCES)
    assert mod.get_config("").embodied.camera.width >= 1280  # θd = 200 px needs frames ≥ 1280×720
    assert collect_config.validate(quick).embodied.camera.width == 320
    with pytest.raises(ValueError, match="unknown config argument 'quik'; did you mean 'quick'"):
        mod.get_config("quik")
