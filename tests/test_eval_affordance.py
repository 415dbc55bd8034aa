"""Affordance pointing: the four dataset loaders on fixture files written here, per-dataset mask handling
(soft / binary / 3-channel), point parsing with the regex fallback, off-image points, rescaling to the
mask resolution, id-keyed alignment (the RoboSpatial null-mask case), and the reference agents."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from navimaster_jax.actions import Action, ActionType
from navimaster_jax.eval import affordance as aff
from navimaster_jax.eval.agents import CentreAgent, OracleAgent, Response, format_response
from navimaster_jax.eval.heldout import heldout_affordance_trajectories
from navimaster_jax.eval.predictions import collect_responses

W, H = 80, 60


def moveto(x, y, scale=(1.0, 1.0)):
    return Response(format_response(Action(ActionType.MOVETO, point=(x, y))), scale)


def _img(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((H, W, 3), 120, np.uint8)).save(path)


def _mask(path, value=255, box=(10, 10, 30, 30), channels=1, size=(W, H)):
    """A mask file with `value` inside box (x0, y0, x1, y1), 0 elsewhere."""
    path.parent.mkdir(parents=True, exist_ok=True)
    m = np.zeros((size[1], size[0]), np.uint8)
    x0, y0, x1, y1 = box
    m[y0:y1, x0:x1] = value
    if channels == 3:
        m = np.stack([m, np.zeros_like(m), np.zeros_like(m)], -1)  # only channel 0 carries the mask
    Image.fromarray(m).save(path)


def test_read_mask_soft_binary_and_channels(tmp_path):
    _mask(tmp_path / "m.png", value=128)
    soft, binary = aff.read_mask(tmp_path / "m.png", "soft"), aff.read_mask(tmp_path / "m.png", "binary")
    assert soft[15, 15] == pytest.approx(128 / 255) and soft[0, 0] == 0.0
    assert binary[15, 15] == 1.0 and binary.dtype == np.float32
    _mask(tmp_path / "c.png", value=255, channels=3)
    assert aff.read_mask(tmp_path / "c.png", "soft")[15, 15] == 1.0
    with pytest.raises(FileNotFoundError, match="missing mask"):
        aff.read_mask(tmp_path / "none.png", "soft", where="x")
    with pytest.raises(ValueError, match="mask_mode"):
        aff.read_mask(tmp_path / "m.png", "fuzzy")


def test_mask_score_hand_computed():
    mask = np.zeros((H, W), np.float32)
    mask[10:30, 10:30] = 0.5
    assert aff.mask_score([(15, 15)], mask, (W, H)) == 0.5
    assert aff.mask_score([(15, 15), (50, 50)], mask, (W, H)) == 0.25  # mean over points
    assert aff.mask_score([(100, 15)], mask, (W, H)) == 0.0  # off-image
    assert aff.mask_score([(-0.5, 15)], mask, (W, H)) == 0.0
    assert aff.mask_score([], mask, (W, H)) == 0.0
    small = mask[::2, ::2]  # (30, 40): the mask stored at half the image resolution
    assert aff.mask_score([(24, 24)], small, (W, H)) == 0.5  # (24, 24) → (12, 12) in the mask
    assert aff.mask_score([(34, 34)], small, (W, H)) == 0.0


def test_predicted_points_parse_fallback_and_scale():
    assert aff.predicted_points(moveto(10, 20)) == ([(10.0, 20.0)], "parsed")
    assert aff.predicted_points(moveto(10, 20, (0.5, 0.5))) == ([(20.0, 40.0)], "parsed")
    text = "I think {'action': 'moveto', 'point': [12, 20]}\nor {'point': [30, 40]}"  # not strict JSON
    assert aff.predicted_points(Response(text)) == ([(12.0, 20.0), (30.0, 40.0)], "regex")
    assert aff.predicted_points(Response("nothing here [1, 2]")) == ([], "none")
    assert aff.predicted_points(None) == ([], "none")


def _where2place(root):
    lines = [
        {
            "question_id": 10,
            "image": "a.png",
            "text": "Free space left of the cup. Your answer should be "
            "formatted as a list of tuples, normalized",
        },
        {"question_id": 11, "image": "a.png", "text": "Free space right of the cup."},
    ]
    (root).mkdir(parents=True, exist_ok=True)
    (root / "point_questions.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    _img(root / "images" / "a.png")
    img = Image.fromarray(np.where(np.arange(W)[None, :].repeat(H, 0) < 40, 255, 0).astype(np.uint8))
    (root / "masks").mkdir()
    img.save(root / "masks" / "00.jpg", quality=90)  # JPEG: soft values near the edge
    _mask(root / "masks" / "01.jpg", value=255, box=(60, 0, 80, 60))


def test_where2place_loader_and_scores(tmp_path):
    _where2place(tmp_path / "w2p")
    recs = aff.load_where2place(tmp_path / "w2p")
    assert [r.record_id for r in recs] == ["10", "11"]
    assert recs[0].question == "Free space left of the cup."  # the dataset's format sentence is dropped
    assert recs[1].mask.name == "01.jpg" and recs[0].mask_mode == "soft"
    m, scores = aff.affordance_metrics(recs, collect_responses(aff.queries(recs), OracleAgent()))
    assert m["SR"] > 99.0 and m["n"] == 2
    m, scores = aff.affordance_metrics(recs, {"10": moveto(5, 5), "11": moveto(5, 5)})
    assert scores["10"] > 0.95 and scores["11"] == 0.0


def test_robospatial_null_mask_is_skipped_not_shifted(tmp_path):
    root = tmp_path / "rs"
    _img(root / "images" / "a.png")
    _mask(root / "masks" / "m0.png", box=(0, 0, 20, 20))
    _mask(root / "masks" / "m2.png", box=(60, 40, 80, 60))
    items = [
        {"img": "images/a.png", "question": "Q0", "mask": "masks/m0.png", "category": "context"},
        {"img": "images/a.png", "question": "Q1", "mask": None, "category": "context"},
        {"img": "images/a.png", "question": "Q2", "mask": "masks/m2.png", "category": "context"},
        {"img": "images/a.png", "question": "Q3", "mask": "masks/m2.png", "category": "compatibility"},
    ]
    (root / "annotations.json").write_text(json.dumps(items))
    skipped: list[str] = []
    recs = aff.load_robospatial(root, skipped=skipped)
    assert [r.record_id for r in recs] == ["0", "2"] and skipped == ["1"]
    # answers for 0 (a miss) and 2 (a hit): keyed by id, the null-mask row shifts nothing
    m, scores = aff.affordance_metrics(recs, {"0": moveto(70, 50), "2": moveto(70, 50)})
    assert scores == {"0": 0.0, "2": 1.0} and m["SR"] == 50.0


def test_refspatial_three_channel_masks(tmp_path):
    base = tmp_path / "rsb" / "Unseen"
    _img(base / "image" / "3.png")
    _mask(base / "mask" / "3.png", value=255, channels=3)
    (base / "question.json").write_text(
        json.dumps(
            [
                {
                    "id": 3,
                    "object": "x",
                    "prompt": "Point to the box.",
                    "suffix": "Your answer ...",
                    "rgb_path": "image/3.png",
                    "mask_path": "mask/3.png",
                    "category": "location",
                    "step": 2,
                }
            ]
        )
    )
    recs = aff.load_refspatial(tmp_path / "rsb")
    assert recs[0].record_id == "Unseen/3" and recs[0].question == "Point to the box."
    assert aff.affordance_metrics(recs, {"Unseen/3": moveto(20, 20)})[0]["SR"] == 100.0
    with pytest.raises(ValueError, match="missing field 'mask_path'"):
        (base / "question.json").write_text(json.dumps([{"id": 1, "prompt": "p", "rgb_path": "image/3.png"}]))
        aff.load_refspatial(tmp_path / "rsb")


def test_roborefit_binary_threshold(tmp_path):
    root = tmp_path / "rr"
    _img(root / "final_dataset" / "testA" / "image" / "1.png")
    _mask(root / "final_dataset" / "testA" / "mask" / "1.png", value=5)  # faint but > 0: a full hit
    q = [
        {
            "num": 12,
            "text": "the blue cup",
            "rgb_path": "final_dataset/testA/image/1.png",
            "mask_path": "final_dataset/testA/mask/1.png",
            "bbox": [10, 10, 30, 30],
        }
    ]
    (root / "final_dataset" / "testA" / "roborefit_testA.json").write_text(json.dumps(q))
    recs = aff.load_roborefit(root)
    assert recs[0].record_id == "12" and recs[0].mask_mode == "binary"
    m, _ = aff.affordance_metrics(recs, {"12": moveto(15, 15), "99": moveto(1, 1)})
    assert m["SR"] == 100.0 and m["alignment"]["extra_ids"] == ["99"]
    m, _ = aff.affordance_metrics(recs, {})
    assert m["SR"] == 0.0 and m["alignment"]["missing_ids"] == ["12"] and m["unparsed"] == 1
    with pytest.raises(FileNotFoundError, match=r"roborefit_testB\.json"):
        aff.load_roborefit(root, split="testB")


def test_oracle_point_and_off_image_count():
    mask = np.zeros((30, 40), np.float32)
    mask[5:10, 20:30] = 0.7
    mask[7, 25] = 0.9
    x, y = aff.oracle_point(mask, (80, 60))  # the single best pixel (25, 7), as an image point
    assert (x, y) == (51.0, 15.0) and aff.mask_score([(x, y)], mask, (80, 60)) == pytest.approx(0.9)
    rec = aff.AffordanceRecord("a", "affordance_sim", "q", np.zeros((60, 80, 3), np.uint8), mask, "binary")
    m, _ = aff.affordance_metrics([rec], {"a": moveto(200, 10)})
    assert m["off_image"] == 1 and m["SR"] == 0.0


@pytest.mark.slow
def test_sim_affordance_reference_agents():
    emb = {
        "camera": {
            "width": 96,
            "height": 54,
            "hfov_deg": 90.0,
            "camera_height": 1.25,
            "base_pitch_deg": 25.0,
        },
        "scene": {"rows": 1, "cols": 2, "room_size": (3.5, 5.0), "objects_per_room": (2, 4), "max_boxes": 48},
        "episode": {"affordance_min_pixels": 0.004},
    }
    trajs = heldout_affordance_trajectories(3, emb)
    recs = aff.sim_records(trajs)
    sr = {
        a.name: aff.affordance_metrics(recs, collect_responses(aff.queries(recs), a))[0]["SR"]
        for a in (OracleAgent(), CentreAgent())
    }
    assert sr["oracle"] == 100.0 and sr["centre"] < 100.0
