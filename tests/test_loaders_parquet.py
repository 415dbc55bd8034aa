"""The NaviMaster / GUI-R1 parquet reader on small files written independently of it: pyarrow tables built
straight from python dicts with the references' field layout (official_code.md §1.2, eval_protocols.md
§2.3 / §8), PNG bytes made with PIL. Also the training pools and the GUI eval suites fed from parquet."""

from __future__ import annotations

import io
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from configs import eval_standin
from navimaster_jax.actions import Action, ActionType, Direction, Domain
from navimaster_jax.data import prompts
from navimaster_jax.data.dataset import DatasetWriter
from navimaster_jax.data.loaders.common import LoaderError, LoadStats
from navimaster_jax.data.loaders.parquet import is_parquet_source, load_parquet, parquet_files, split_spec
from navimaster_jax.data.pools import DataError, load_pools
from navimaster_jax.data.samples import load_image, samples_from_trajectory
from navimaster_jax.data.trajectory import EncodedImage, Step, Trajectory
from navimaster_jax.eval.agents import make_agent
from navimaster_jax.eval.config import validate
from navimaster_jax.eval.runner import evaluate

W, H = 60, 100  # the stored screenshots


def _png(value: int = 0, w: int = W, h: int = H) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.full((h, w, 3), value, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _gui(action="click", bbox=(30, 50), text="no input text", task="high", **extra):
    """One GUI-R1-style row: image as the HF Image struct {'bytes', 'path'}, as the released files hold."""
    row = {"image": {"bytes": _png(7), "path": None}, "instruction": "Open the settings of the Gmail app",
           "history": " \nStep 1: Open Gmail\n\n", "task_type": task, "gt_action": action,
           "gt_bbox": list(bbox), "gt_input_text": text, "group": "android"}  # fmt: skip
    row.update(extra)
    return row


def _write(path, rows):
    """One column per key of any row (a row without it holds null), two rows per row group."""
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    pq.write_table(pa.table({k: [r.get(k) for r in rows] for k in keys}), path, row_group_size=2)
    return path


def _one(tmp_path, row, **kw):
    return list(load_parquet(_write(tmp_path / "t.parquet", [row]), **kw))


def _action(tmp_path, row, **kw) -> Action:
    (traj,) = _one(tmp_path, row, **kw)
    return traj.steps[0].action


def test_gui_row_every_field(tmp_path):
    path = _write(tmp_path / "androidcontrol_high_test.parquet", [_gui(ui_type="click")])
    (traj,) = list(load_parquet(path))
    step = traj.steps[0]
    assert traj.instruction == "Open the settings of the Gmail app" and traj.domain == Domain.GUI
    assert traj.source == "gui_r1" and traj.episode_id == "androidcontrol_high_test-0" and len(traj) == 1
    assert traj.meta == {"task_type": "high", "file": path.name, "row": 0, "instruction_mode": "high",
                         "group": "android", "ui_type": "click"}  # fmt: skip
    assert step.image.shape == (H, W, 3) and step.image.dtype == np.uint8 and (step.image == 7).all()
    assert step.action == Action(ActionType.CLICK, point=(30.0, 50.0))  # pixels of the stored image
    assert step.meta["history_text"] == " \nStep 1: Open Gmail\n\n"  # verbatim
    (sample,) = samples_from_trajectory(traj)
    assert sample.history == [] and sample.history_text == step.meta["history_text"]
    text = prompts.prompt_text(sample)
    assert "History:\n \nStep 1: Open Gmail" in text and '"open_app"' in text  # GUI-R1 prompts offer open_app


@pytest.mark.parametrize(
    "action,bbox,text,want",
    [
        ("long_press", (10, 20), "no input text", Action(ActionType.LONG_PRESS, point=(10, 20))),
        ("type", (-100, -100), "Leonardo", Action(ActionType.INPUT_TEXT, text="Leonardo")),
        ("type", (0, 0), "Leonardo", Action(ActionType.INPUT_TEXT, text="Leonardo")),  # [0,0] = none here
        ("input_text", (5, 6), "hi", Action(ActionType.INPUT_TEXT, point=(5, 6), text="hi")),
        ("open_app", (-100, -100), "Clock", Action(ActionType.OPEN_APP, text="Clock")),
        ("wait", (-100, -100), "no input text", Action(ActionType.WAIT)),
        ("press_back", (-100, -100), "no input text", Action(ActionType.NAVIGATE_BACK)),
        ("navigate_home", (0, 0), "no input text", Action(ActionType.NAVIGATE_HOME)),
        ("click", (0, 0), "no input text", Action(ActionType.CLICK, point=(0, 0))),  # a real corner tap
        ("click", (30, 50, 40, 60), "", Action(ActionType.CLICK, point=(30, 50))),  # the first two entries
    ],
)
def test_gui_actions_and_the_none_bbox(tmp_path, action, bbox, text, want):
    assert _action(tmp_path, _gui(action, bbox, text)) == want


@pytest.mark.parametrize(
    "convention,text,want",
    [("content", "DOWN", Direction.DOWN), ("content", "left", Direction.LEFT),
     ("finger", "DOWN", Direction.UP), ("finger", "LEFT", Direction.RIGHT)],
)  # fmt: skip
def test_scroll_direction_conventions(tmp_path, convention, text, want):
    """gt_input_text: AndroidControl names the content direction (kept), GUI-Odyssey the finger's (flipped)."""
    a = _action(tmp_path, _gui("scroll", (-100, -100), text), scroll_convention=convention)
    assert a == Action(ActionType.SCROLL, direction=want)


def test_scroll_start_end_and_a_contradicting_direction(tmp_path):
    swipe_up = (30, 80, 30, 20)  # finger moves up: content scrolls down
    a = _action(tmp_path, _gui("scroll", swipe_up, "UP"), scroll_convention="finger")
    assert a.point == (30, 80) and a.end_point == (30, 20) and a.direction is Direction.DOWN
    with pytest.raises(LoaderError, match=r"row 0: column 'gt_input_text': 'UP' read as content direction"):
        _one(tmp_path, _gui("scroll", swipe_up, "UP"), scroll_convention="content")


def test_orig_frame_columns_rescale_to_the_stored_image(tmp_path):
    """GUI-R1's AC test parquet: gt_bbox in pixels of the orig_w × orig_h screenshot."""
    a = _action(tmp_path, _gui(bbox=(60, 100), orig_w=2 * W, orig_h=2 * H))
    assert a.point == (30.0, 50.0)
    with pytest.raises(LoaderError, match=r"column 'gt_bbox': point \(130, 10\) lies off the 120x200 image"):
        _one(tmp_path, _gui(bbox=(130, 10), orig_w=2 * W, orig_h=2 * H))


def test_image_as_raw_bytes_and_as_a_path(tmp_path):
    (raw,) = _one(tmp_path, _gui(image=_png(3)))  # a binary column, not the struct
    assert (raw.steps[0].image == 3).all()
    (tmp_path / "shots").mkdir()
    (tmp_path / "shots" / "a.png").write_bytes(_png(9))
    (rel,) = _one(tmp_path, _gui(image="shots/a.png"))  # relative to the parquet file's folder
    assert (rel.steps[0].image == 9).all() and rel.steps[0].image.shape == (H, W, 3)
    with pytest.raises(LoaderError, match=r"row 0: column 'image': .*gone\.png"):
        _one(tmp_path, _gui(image={"bytes": None, "path": "gone.png"}))


def test_navigation_rows(tmp_path):
    base = {"image": {"bytes": _png(), "path": None}, "instruction": "find the sofa", "task_type": "navigation",
            "history": "Step 1: moveto", "depth_path": "d/0.png"}  # fmt: skip
    rows = [dict(base, gt_action=g) for g in ("(12, 34)", "(12,34)", "turn_back", "stop", "look_down")]
    trajs = list(load_parquet(_write(tmp_path / "nav.parquet", rows)))
    acts = [t.steps[0].action for t in trajs]
    assert acts[0] == acts[1] == Action(ActionType.MOVETO, point=(12, 34))
    assert [a.type for a in acts[2:]] == [ActionType.TURN_AROUND, ActionType.STOP, ActionType.LOOK_DOWN]
    t = trajs[0]
    assert (
        t.domain == Domain.EMBODIED and t.meta["task"] == "navigation" and t.meta["depth_path"] == "d/0.png"
    )
    assert t.steps[0].depth is None and t.steps[0].meta["history_text"] == "Step 1: moveto"
    (s,) = samples_from_trajectory(t)
    assert s.task == "navigation" and "history being 'Step 1: moveto'" in prompts.prompt_text(s)


def test_robopoint_and_affordance_rows(tmp_path):
    img = {"bytes": _png(), "path": None}
    robo = [
        {"image": img, "instruction": "<image>\nPoint to free space left of the cup", "task_type": "robopoint",
         "gt_action": "", "gt": [20, 30]},
        {"image": img, "instruction": "Where can I put it?", "task_type": "affordance", "gt_action": "click",
         "gt_bbox": [10, 20, 30, 40]},
    ]  # fmt: skip
    a, c = load_parquet(_write(tmp_path / "e.parquet", robo))
    assert a.instruction == "Point to free space left of the cup"  # the <image> marker is ours to place
    assert a.steps[0].action == Action(ActionType.MOVETO, point=(20, 30)) and a.meta["task"] == "affordance"
    assert a.source == "robopoint" and a.domain == Domain.EMBODIED
    assert c.steps[0].action == Action(ActionType.MOVETO, point=(20, 30))  # the box centre
    assert c.steps[0].target_box == (10, 20, 30, 40)
    (b,) = _one(tmp_path, {"image": img, "instruction": "q", "task_type": "robopoint", "gt": "(21, 31)"})
    assert b.steps[0].action.point == (21, 31)  # a point string in `gt`
    (s,) = samples_from_trajectory(c)
    assert s.task == "affordance" and s.history_text is None


def test_mygui_and_aguvis_rows(tmp_path):
    rows = [_gui(task="mygui", instruction="<image>Task: send hi. History: Step 1: open chat"),
            _gui(task="aguvis", instruction="Please click settings <image>")]  # fmt: skip
    m, a = load_parquet(_write(tmp_path / "g.parquet", rows))
    assert m.instruction == "Task: send hi. History: Step 1: open chat" and m.source == "navimaster_gui"
    assert "history_text" not in m.steps[0].meta  # mygui keeps its history inside the instruction
    assert a.instruction == "Please click settings" and a.source == "aguvis"
    assert '"open_app"' not in prompts.prompt_text(samples_from_trajectory(m)[0])  # the mygui action space


@pytest.mark.parametrize(
    "bad,column",
    [
        ({"image": {"bytes": b"not a png", "path": None}}, "image"),
        ({"task_type": "web_shopping"}, "task_type"),
        ({"task_type": "navigation", "gt_action": "(12; 34)"}, "gt_action"),
        ({"task_type": "robopoint"}, "gt"),  # the file has no `gt` column
        ({"gt_action": "select"}, "gt_action"),
        ({"gt_bbox": [0.5, 0.25]}, "gt_bbox"),  # normalised, not pixels
        ({"gt_action": "wait", "gt_bbox": [3, 4]}, "gt_bbox"),
        ({"gt_action": "scroll", "gt_input_text": "sideways", "gt_bbox": [-100, -100]}, "gt_input_text"),
    ],
)
def test_a_corrupt_row_names_file_row_and_column(tmp_path, bad, column):
    path = _write(tmp_path / "bad.parquet", [_gui(), _gui(**bad)])
    with pytest.raises(LoaderError) as e:
        list(load_parquet(path))
    assert str(e.value).startswith(f"{path} row 1: column {column!r}")


def test_skip_counts_every_row_left_out(tmp_path):
    garbage = {"bytes": b"garbage", "path": None}
    rows = [_gui(), _gui(image=garbage), _gui(task_type="weird"), _gui("complete", (-100, -100)), _gui()]
    stats = LoadStats()
    trajs = list(load_parquet(_write(tmp_path / "s.parquet", rows), on_error="skip", stats=stats))
    assert [t.episode_id for t in trajs] == ["s-0", "s-4"] and (stats.episodes, stats.steps) == (2, 2)
    assert [k for k, _ in stats.skipped_episodes] == ["s.parquet:1", "s.parquet:2"]
    assert "column 'image'" in stats.skipped_episodes[0][1] and "'weird'" in stats.skipped_episodes[1][1]
    assert stats.dropped_steps == {"complete": 1}


def test_batches_limit_and_task_type_filter(tmp_path):
    rows = [_gui(task="low" if i % 2 else "high", instruction=f"step {i}") for i in range(5)]
    path = _write(tmp_path / "b.parquet", rows)
    low = list(load_parquet(path, task_types=("low",), batch_size=2))
    assert [t.episode_id for t in low] == ["b-1", "b-3"]  # row indices run on across batches
    assert [t.instruction for t in load_parquet(path, limit=3, batch_size=2)] == [
        "step 0",
        "step 1",
        "step 2",
    ]
    with pytest.raises(ValueError, match="unknown"):
        list(load_parquet(path, task_types=("web",)))


def test_paths_and_split_selection(tmp_path):
    d = tmp_path / "data"
    for name in ("train.parquet", "train-00001-of-00002.parquet", "androidcontrol_high_test.parquet",
                 "test/part0.parquet", "latest.parquet"):  # fmt: skip
        _write(d / name, [_gui()])
    rel = lambda files: [str(f.relative_to(d)) for f in files]  # noqa: E731
    assert rel(parquet_files(f"{d}@test")) == ["androidcontrol_high_test.parquet", "test/part0.parquet"]
    assert rel(parquet_files(f"{d}@train")) == ["train-00001-of-00002.parquet", "train.parquet"]
    assert rel(parquet_files(str(d))) == sorted(["androidcontrol_high_test.parquet", "latest.parquet",
                                                 "train-00001-of-00002.parquet", "train.parquet"])  # fmt: skip
    assert parquet_files(f"{d}/latest.parquet@train") == [d / "latest.parquet"]  # load_dataset(data_files=…)
    with pytest.raises(LoaderError, match="only has the split 'train'"):
        parquet_files(f"{d}/latest.parquet@test")
    with pytest.raises(LoaderError, match="no parquet file of split 'validation'"):
        parquet_files(f"{d}@validation")
    with pytest.raises(FileNotFoundError, match="hub dataset names are not supported"):
        parquet_files("Thegun/NaviMaster-Dataset-2w@train")
    plain = tmp_path / "plain"
    _write(plain / "rows.parquet", [_gui()])
    assert parquet_files(f"{plain}@train") == [plain / "rows.parquet"]  # no split names: all is train
    assert split_spec("a/b@test") == ("a/b", "test") and split_spec("a@b/c.parquet") == (
        "a@b/c.parquet",
        None,
    )
    with pytest.raises(ValueError, match="PATH@SPLIT"):
        split_spec("data@")
    assert is_parquet_source(str(d)) and is_parquet_source("missing.parquet") and is_parquet_source("x@test")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(LoaderError, match=r"junk\.parquet: not a readable parquet file"):
        list(load_parquet(tmp_path / "junk.parquet"))
    (tmp_path / "empty").mkdir()
    assert not is_parquet_source(str(tmp_path / "nothing")) and not is_parquet_source(str(tmp_path / "empty"))


class _Cmap:
    scale_xy = (1.0, 1.0)


class _FakeEncoder:
    """What load_pools reads of the policy's PromptEncoder: characters stand in for tokens."""

    prompt_style = "compact"

    class image_processor:  # an attribute on PromptEncoder
        @staticmethod
        def coordinate_map(h, w):
            return _Cmap()

    @staticmethod
    def count_tokens(messages, sizes):
        return sum(len(c.get("text", "")) for m in messages for c in m["content"])


def _noisy_png(seed: int, w: int = W, h: int = H) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(seed).integers(0, 256, (h, w, 3), np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def test_lazy_images_keep_rows_encoded_until_load_image_decodes_the_eager_pixels(tmp_path):
    """lazy_images (the trainer with several processes): every observation a zero-stride placeholder of the
    header's size, its bytes (struct or binary column) or its file kept in image_file; load_image decodes the
    eager loader's pixels exactly. A header that does not parse fails at load, bytes that do not decode fail
    in load_image, each naming file, row and column."""
    (tmp_path / "mixed" / "shots").mkdir(parents=True)
    (tmp_path / "mixed" / "shots" / "a.png").write_bytes(_noisy_png(2, 64, 72))
    rows = [_gui(image={"bytes": _noisy_png(0), "path": None}), _gui(image=_noisy_png(1, 80, 50)),
            _gui(image="shots/a.png")]  # fmt: skip
    for name, row in zip("abc", rows):  # one column type per file: a struct, a binary, a path
        _write(tmp_path / "mixed" / f"{name}.parquet", [row])
    path = tmp_path / "mixed"
    eager, lazy = list(load_parquet(path)), list(load_parquet(path, lazy_images=True))
    assert len(eager) == len(lazy) == 3
    for a, b in zip(eager, lazy):
        (sa,), (sb,) = samples_from_trajectory(a), samples_from_trajectory(b)
        assert sb.image.shape == sa.image.shape and sb.image.strides[:2] == (0, 0) and sb.image_file
        assert sb.action == sa.action and sb.history_text == sa.history_text
        got = load_image(sb)
        assert got.image_file is None and load_image(sa) is sa
        np.testing.assert_array_equal(got.image, sa.image)
    assert isinstance(lazy[0].steps[0].image_file, EncodedImage) and lazy[2].steps[0].image_file.endswith(
        "a.png"
    )
    with pytest.raises(LoaderError, match=r"t\.parquet row 0: column 'image': cannot decode image"):
        list(load_parquet(_write(tmp_path / "t.parquet", [_gui(image=b"not a png")]), lazy_images=True))
    with pytest.raises(LoaderError, match=r"row 0: column 'image': missing screenshot .*gone\.png"):
        list(load_parquet(_write(tmp_path / "t.parquet", [_gui(image="gone.png")]), lazy_images=True))
    cut = _noisy_png(3)
    (traj,) = load_parquet(
        _write(tmp_path / "t.parquet", [_gui(image=cut[: len(cut) // 2])]), lazy_images=True
    )
    (sample,) = samples_from_trajectory(traj)  # the header parses; the body is cut
    with pytest.raises(LoaderError, match=r"t\.parquet row 0: column 'image': cannot decode image"):
        load_image(sample)
    pools, _ = load_pools([str(path)], _FakeEncoder(), max_prompt_length=100_000, lazy_images=True)
    assert all(s.image_file is not None for s in pools["gui"]) and len(pools["gui"]) == 3


def test_training_pools_read_parquet_and_dataset_dirs(tmp_path):
    nav = {"image": {"bytes": _png(), "path": None}, "instruction": "find the bed", "task_type": "navigation",
           "gt_action": "(5, 6)", "history": "None"}  # fmt: skip
    _write(tmp_path / "mix" / "train.parquet", [_gui(task="mygui"), nav, _gui("complete", (-100, -100))])
    _write(tmp_path / "mix" / "test.parquet", [_gui()])
    with DatasetWriter(str(tmp_path / "ds")) as w:
        w.append(Trajectory("go", Domain.GUI, [Step(np.zeros((H, W, 3), np.uint8), Action(ActionType.WAIT))],
                            "gui_sim", "e0"))  # fmt: skip
    roots = [f"{tmp_path / 'mix'}@train", str(tmp_path / "ds")]
    pools, counts = load_pools(roots, _FakeEncoder(), max_prompt_length=100_000)
    assert counts == {"trajectories": 3, "samples": 3, "rejected": 0, "dropped": 1}  # test.parquet not read
    assert [s.source for s in pools["gui"]] == ["navimaster_gui", "gui_sim"]
    assert pools["embodied"][0].action == Action(ActionType.MOVETO, point=(5, 6))
    with pytest.raises(DataError, match=r"dataset_dirs: .*t\.parquet row 0: column 'image'"):
        _write(tmp_path / "t.parquet", [_gui(image=b"x")])
        load_pools([str(tmp_path / "t.parquet")], _FakeEncoder(), max_prompt_length=100)
    with pytest.raises(DataError, match=r"dataset directory not found: .*nope .*PATH@SPLIT"):
        load_pools([str(tmp_path / "nope")], _FakeEncoder(), max_prompt_length=100)
    # config.data.parquet_scroll_convention reaches the reader: "finger" flips a direction-text scroll
    _write(tmp_path / "s.parquet", [_gui("scroll", (-100, -100), "UP", task="mygui")])
    for convention, want in (("content", Direction.UP), ("finger", Direction.DOWN)):
        got, _ = load_pools([str(tmp_path / "s.parquet")], _FakeEncoder(), max_prompt_length=100_000,
                            parquet_scroll_convention=convention)  # fmt: skip
        assert got["gui"][0].action.direction is want
    from navimaster_jax.train.config import DataConfig

    with pytest.raises(ValueError, match="parquet_scroll_convention"):
        DataConfig(parquet_scroll_convention="thumb")


def test_eval_suites_from_gui_r1_parquets(tmp_path):
    ac = tmp_path / "ac"
    _write(ac / "androidcontrol_high_test.parquet", [_gui(), _gui("scroll", (-100, -100), "DOWN")])
    _write(ac / "androidcontrol_low_test.parquet", [_gui("open_app", (-100, -100), "Clock", task="low")])
    swipe = _gui("scroll", (30, 80, 30, 20), "UP", task="high", group="web")
    ody = _write(tmp_path / "odyssey_test.parquet", [swipe, _gui("complete", (-100, -100))])
    c = eval_standin.get_config("quick")
    c.suites = "android_control_high,android_control_low,gui_odyssey"
    c.android_control.path, c.gui_odyssey.root = f"{ac}@test", str(ody)
    c.report.case_study_per_suite, c.android_control.limit_episodes = 0, None
    out = tmp_path / "out"
    res = evaluate(c, make_agent("oracle"), str(out), progress=False, log=lambda s: None)
    for suite, n in (("android_control_high", 2), ("android_control_low", 1), ("gui_odyssey", 1)):
        assert res[suite]["n"] == n and res[suite]["navimaster"]["SR"] == 100.0
    ids = [json.loads(x)["id"] for x in open(out / "predictions" / "android_control_high.jsonl")]
    assert ids == [
        "android_control/androidcontrol_high_test-0/0",
        "android_control/androidcontrol_high_test-1/0",
    ]
    c.android_control.path, c.suites = str(ac / "androidcontrol_high_test.parquet"), "android_control_low"
    res = evaluate(c, make_agent("oracle"), str(out), progress=False, log=lambda s: None)
    assert "no rows of task_type 'low'" in res["skipped"]["android_control_low"]
    c.gui_odyssey.root, c.gui_odyssey.limit_episodes, c.suites = f"{ac}@test", None, "gui_odyssey"
    # high- and low-level rows are two benchmarks: one suite never scores them together
    with pytest.raises(ValueError, match=r"mixes task types \['high', 'low'\]"):
        evaluate(c, make_agent("oracle"), str(out), progress=False, log=lambda s: None)


@pytest.mark.parametrize(
    "override,match",
    [
        ({"android_control": {"path": "data@"}}, "android_control: path: 'data@'.*PATH@SPLIT"),
        ({"gui_odyssey": {"root": "o.parquet", "split": "random:test"}}, "root=PATH@SPLIT"),
        ({"gui_odyssey": {"scroll_convention": "thumb"}}, "scroll_convention must be"),
    ],
)
def test_eval_config_refuses_bad_parquet_settings(override, match):
    with pytest.raises(ValueError, match=match):
        validate(override)
