"""Image preprocessing, prompt encoding and coordinate mapping against transformers' Qwen2.5-VL processor."""

import json
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from navimaster_jax.models import standin
from navimaster_jax.models.processor import (
    CoordinateMap,
    ImageProcessor,
    ImageProcessorConfig,
    smart_resize,
)
from navimaster_jax.models.tokenizer import IMAGE_PAD, PromptEncoder, choose_bucket


def hf_ip():
    """transformers' PIL image processor, imported on first use: the import (torch with it) takes seconds, and
    every pytest-xdist worker collects this module whether or not it runs it."""
    from transformers.models.qwen2_vl import image_processing_pil_qwen2_vl

    return image_processing_pil_qwen2_vl


MIN_PX, MAX_PX = 56 * 56, 448 * 448


def _rand_image(h, w, c=3, seed=0):
    shape = (h, w) if c == 0 else (h, w, c)
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return standin.write_standin(tmp_path_factory.mktemp("tiny"), "tiny", seed=0)


@pytest.fixture(scope="module")
def encoder(model_dir):
    return PromptEncoder.from_pretrained(model_dir, buckets=(32, 64, 128))


@pytest.fixture(scope="module")
def hf_processor(model_dir):
    """transformers' Qwen2_5_VLProcessor built without a video processor (torchvision does not import here)."""
    from transformers import AutoTokenizer, Qwen2_5_VLProcessor

    class _NoVideoProcessor(Qwen2_5_VLProcessor):
        def check_argument_for_proper_class(self, argument_name, argument):
            return None  # the class check looks up the video-processor registry, which needs torchvision

    tok = AutoTokenizer.from_pretrained(model_dir)
    ip = hf_ip().Qwen2VLImageProcessorPil.from_pretrained(model_dir)
    return _NoVideoProcessor(
        image_processor=ip, tokenizer=tok, video_processor=None, chat_template=tok.chat_template
    )


# ------------------------------------------------------------------------------------------------ pixels


@pytest.mark.parametrize(
    "h, w, c",
    [
        (84, 112, 3),  # plain
        (20, 30, 3),  # below min_pixels: upscaled
        (1000, 700, 3),  # above max_pixels: downscaled
        (42, 70, 3),  # banker's-rounding tie (70/28 = 2.5)
        (300, 301, 3),
        (28, 28 * 150, 3),  # extreme but allowed aspect ratio
        (57, 90, 4),  # RGBA array: alpha onto white
        (64, 48, 0),  # greyscale (H, W)
    ],
)
def test_pixel_values_match_transformers(h, w, c):
    img = _rand_image(h, w, c, seed=h * w)
    hf_img = img[..., None] if img.ndim == 2 else img  # transformers wants (H, W, 1) for a grey array
    ref = hf_ip().Qwen2VLImageProcessorPil(min_pixels=MIN_PX, max_pixels=MAX_PX)(images=[hf_img])
    ours = ImageProcessor(ImageProcessorConfig(min_pixels=MIN_PX, max_pixels=MAX_PX)).preprocess(img)
    np.testing.assert_array_equal(ours.grid_thw, np.asarray(ref["image_grid_thw"]))
    assert ours.pixel_values.dtype == np.float32 and ours.pixel_values.shape[1] == 1176
    np.testing.assert_allclose(ours.pixel_values, np.asarray(ref["pixel_values"]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("mode", ["RGBA", "L", "P", "LA"])
def test_pil_modes_match_transformers(mode):
    base = Image.fromarray(_rand_image(70, 90, 4, seed=3), "RGBA")
    img = base.convert(mode)
    ref = hf_ip().Qwen2VLImageProcessorPil(min_pixels=MIN_PX, max_pixels=MAX_PX)(images=[img])
    ours = ImageProcessor(ImageProcessorConfig(min_pixels=MIN_PX, max_pixels=MAX_PX)).preprocess(img)
    np.testing.assert_allclose(ours.pixel_values, np.asarray(ref["pixel_values"]), atol=1e-5, rtol=0)


def test_several_images_concatenate_in_order(model_dir):
    imgs = [_rand_image(84, 112, seed=1), _rand_image(200, 60, seed=2), _rand_image(56, 56, seed=3)]
    ref = hf_ip().Qwen2VLImageProcessorPil.from_pretrained(model_dir)(images=imgs)
    pv, grid, coords = ImageProcessor.from_pretrained(model_dir)(imgs)
    np.testing.assert_array_equal(grid, np.asarray(ref["image_grid_thw"]))
    np.testing.assert_allclose(pv, np.asarray(ref["pixel_values"]), atol=1e-5, rtol=0)
    assert [m.original_size for m in coords] == [(84, 112), (200, 60), (56, 56)]
    pv0, grid0, _ = ImageProcessor()([])
    assert pv0.shape == (0, 1176) and grid0.shape == (0, 3)


def test_patch_row_order_is_merge_blocks():
    # Row r of a 2x2 merge block k holds the patch at (2*bh + r//2, 2*bw + r%2): check against a hand gather.
    cfg = ImageProcessorConfig(min_pixels=56 * 56, max_pixels=56 * 84, do_normalize=False)
    img = _rand_image(56, 84, seed=5)
    out = ImageProcessor(cfg).preprocess(img).pixel_values  # (4*6, 1176)
    x = img.astype(np.float64) / 255
    rows = []
    for bh in range(2):
        for bw in range(3):
            for r in range(4):
                ph, pw = 2 * bh + r // 2, 2 * bw + r % 2
                patch = x[ph * 14 : ph * 14 + 14, pw * 14 : pw * 14 + 14].transpose(2, 0, 1)  # (C, 14, 14)
                rows.append(np.stack([patch, patch], axis=1).reshape(-1))  # (C, T=2, 14, 14)
    np.testing.assert_allclose(out, np.array(rows), atol=1e-6)


# ------------------------------------------------------------------------------------------------ smart_resize


def test_smart_resize_hand_values():
    assert smart_resize(42, 70) == (56, 56)  # 2.5 → 2 (half to even), then 56·56 ≥ min
    assert smart_resize(98, 98, min_pixels=28 * 28) == (112, 112)  # 3.5 → 4
    assert smart_resize(70, 70, min_pixels=28 * 28) == (56, 56)  # 2.5 → 2
    assert smart_resize(10, 10) == (56, 56)  # too small: scaled up to min_pixels
    assert smart_resize(1000, 700, max_pixels=MAX_PX) == (532, 364)


@settings(max_examples=200, deadline=None)
@given(
    h=st.integers(1, 5000),
    w=st.integers(1, 5000),
    lo=st.sampled_from([28 * 28, 56 * 56, 262144]),
    hi=st.sampled_from([50176, 200704, 1258291, 12845056]),
)
def test_smart_resize_equals_transformers(h, w, lo, hi):
    if max(h, w) / min(h, w) > 200:
        with pytest.raises(ValueError, match="aspect ratio"):
            smart_resize(h, w, 28, lo, hi)
        with pytest.raises(ValueError, match="aspect ratio"):
            hf_ip().smart_resize(h, w, 28, lo, hi)
        return
    assert smart_resize(h, w, 28, lo, hi) == hf_ip().smart_resize(h, w, 28, lo, hi)


def test_smart_resize_bad_inputs():
    with pytest.raises(ValueError, match="absolute aspect ratio must be smaller than 200"):
        smart_resize(10, 2010)
    with pytest.raises(ValueError, match="positive"):
        smart_resize(0, 10)


# ------------------------------------------------------------------------------------------------ config files


@pytest.mark.parametrize(
    "fields",
    [
        {"min_pixels": 1000, "max_pixels": 90000},  # hub form
        {"size": {"shortest_edge": 2000, "longest_edge": 80000}},  # transformers 5 form
        {"min_pixels": 1000, "max_pixels": 90000, "size": {"shortest_edge": 2000, "longest_edge": 80000}},
        {},  # class defaults
    ],
)
def test_config_key_forms_read_like_transformers(tmp_path, fields):
    (tmp_path / "preprocessor_config.json").write_text(
        json.dumps({"image_processor_type": "Qwen2VLImageProcessor", **fields})
    )
    ours = ImageProcessorConfig.from_pretrained(tmp_path)
    ref = hf_ip().Qwen2VLImageProcessorPil.from_pretrained(tmp_path)
    assert (ours.min_pixels, ours.max_pixels) == (ref.size["shortest_edge"], ref.size["longest_edge"])
    img = _rand_image(400, 333, seed=9)
    np.testing.assert_allclose(
        ImageProcessor(ours).preprocess(img).pixel_values,
        np.asarray(ref(images=[img])["pixel_values"]),
        atol=1e-5,
    )


def test_from_pretrained_overrides(model_dir):
    ip = ImageProcessor.from_pretrained(model_dir, max_pixels=MAX_PX, min_pixels=None)
    assert (ip.config.min_pixels, ip.config.max_pixels) == (MIN_PX, MAX_PX)
    assert ip.model_size(1000, 700) == (532, 364) and ip.num_tokens(1000, 700) == 38 * 26 // 4
    assert ImageProcessor.from_pretrained(model_dir).model_size(1000, 700) == (252, 168)  # tiny: 224² cap


def test_config_errors_name_the_culprit(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"preprocessor_config\.json"):
        ImageProcessorConfig.from_pretrained(tmp_path)
    f = tmp_path / "preprocessor_config.json"
    f.write_text(json.dumps({"min_pixels": 5000, "max_pixels": 100}))
    with pytest.raises(ValueError, match=r"preprocessor_config\.json.*min_pixels"):
        ImageProcessorConfig.from_pretrained(tmp_path)
    f.write_text(json.dumps({"patch_size": -14}))
    with pytest.raises(ValueError, match="patch_size"):
        ImageProcessorConfig.from_pretrained(f)
    with pytest.raises(ValueError, match="uint8"):
        ImageProcessor().preprocess(np.zeros((30, 30, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        ImageProcessor().preprocess(np.zeros((30, 30, 2), np.uint8))


# ------------------------------------------------------------------------------------------------ coordinates


def test_coordinate_map_hand_values():
    m = CoordinateMap(original_size=(720, 1280), model_size=(336, 588))
    assert m.scale_xy == (588 / 1280, 336 / 720)
    np.testing.assert_allclose(m.to_model([640, 360]), [294.0, 168.0])
    np.testing.assert_allclose(m.to_model([[0, 0], [1280, 720]]), [[0, 0], [588, 336]])
    np.testing.assert_allclose(m.to_original([588, 336, 294, 168]), [1280, 720, 640, 360])  # (x1,y1,x2,y2)
    with pytest.raises(ValueError, match="even last axis"):
        m.to_model([1, 2, 3])


def test_coordinate_map_from_processor_matches_resize():
    out = ImageProcessor(ImageProcessorConfig(max_pixels=MAX_PX)).preprocess(_rand_image(1000, 700))
    assert out.coords.original_size == (1000, 700)
    assert out.coords.model_size == (out.grid_thw[0, 1] * 14, out.grid_thw[0, 2] * 14) == (532, 364)


@settings(max_examples=100, deadline=None)
@given(
    size=st.tuples(st.integers(28, 3000), st.integers(28, 3000)),
    model=st.tuples(st.integers(1, 200), st.integers(1, 200)),
    pts=st.lists(st.floats(0, 3000, allow_nan=False), min_size=2, max_size=8).filter(
        lambda v: len(v) % 2 == 0
    ),
)
def test_coordinate_map_round_trip(size, model, pts):
    m = CoordinateMap(size, (model[0] * 28, model[1] * 28))
    np.testing.assert_allclose(m.to_original(m.to_model(pts)), pts, rtol=1e-12, atol=1e-9)
    xy = m.to_model(pts).reshape(-1, 2)
    np.testing.assert_allclose(xy[:, 0], np.array(pts[0::2]) * model[1] * 28 / size[1])  # x scales by width
    np.testing.assert_allclose(xy[:, 1], np.array(pts[1::2]) * model[0] * 28 / size[0])  # y by height


# ------------------------------------------------------------------------------------------------ prompts


def _chat(img=None, text="Find the chair. History: None"):
    parts = ([{"type": "image", "image": img}] if img is not None else []) + [{"type": "text", "text": text}]
    return [{"role": "user", "content": parts}]


def test_prompt_with_image_equals_transformers(encoder, hf_processor):
    img = Image.fromarray(_rand_image(84, 112, seed=11))
    ours = encoder.encode(_chat(img))
    text = hf_processor.apply_chat_template(_chat(img), tokenize=False, add_generation_prompt=True)
    ref = hf_processor(text=[text], images=[img])
    np.testing.assert_array_equal(ours.input_ids, np.asarray(ref["input_ids"][0]))
    np.testing.assert_array_equal(ours.grid_thw, np.asarray(ref["image_grid_thw"]))
    np.testing.assert_allclose(ours.pixel_values, np.asarray(ref["pixel_values"]), atol=1e-5)
    batch = encoder.batch([ours])
    L = batch.input_ids.shape[1]
    np.testing.assert_array_equal(
        batch.mm_token_type_ids[0, L - len(ours.input_ids) :], ref["mm_token_type_ids"][0]
    )
    assert int((ours.input_ids == encoder.image_token_id).sum()) == 6 * 8 // 4


def test_prompt_two_images_and_text_only_equal_transformers(encoder, hf_processor):
    a, b = Image.fromarray(_rand_image(60, 200, seed=1)), Image.fromarray(_rand_image(150, 90, seed=2))
    msgs = [
        {"role": "system", "content": "You are a Navigation Robot."},
        {"role": "user", "content": [{"type": "text", "text": "Before"}, {"type": "image", "image": a}]},
        {"role": "assistant", "content": '<think> ok </think> <answer>[{"action": "turn_left"}]</answer>'},
        {"role": "user", "content": [{"type": "image", "image": b}, {"type": "text", "text": "Now?"}]},
    ]
    text = hf_processor.apply_chat_template(msgs, tokenize=False, add_generation_prompt=True)
    ref = hf_processor(text=[text], images=[a, b])
    ours = encoder.encode(msgs)
    np.testing.assert_array_equal(ours.input_ids, np.asarray(ref["input_ids"][0]))
    np.testing.assert_allclose(ours.pixel_values, np.asarray(ref["pixel_values"]), atol=1e-5)
    text_only = [{"role": "user", "content": "Open the Settings app"}]
    ref_text = hf_processor.tokenizer.apply_chat_template(
        text_only, tokenize=False, add_generation_prompt=True
    )
    np.testing.assert_array_equal(
        encoder.encode(text_only).input_ids, hf_processor.tokenizer(ref_text)["input_ids"]
    )
    assert encoder.encode(text_only).pixel_values.shape == (0, 1176)


def test_bare_markers_processed_images_and_count_tokens(encoder):
    img = _rand_image(300, 200, seed=4)
    full = encoder.encode(_chat(img))
    bare = [
        {
            "role": "user",
            "content": [{"type": "image"}, {"type": "text", "text": "Find the chair. History: None"}],
        }
    ]
    np.testing.assert_array_equal(encoder.encode(bare, images=[img]).input_ids, full.input_ids)
    reused = encoder.encode(bare, images=[encoder.image_processor.preprocess(img)])
    np.testing.assert_array_equal(reused.input_ids, full.input_ids)
    np.testing.assert_array_equal(reused.pixel_values, full.pixel_values)
    assert encoder.count_tokens(bare, image_sizes=[(300, 200)]) == len(full.input_ids)
    with pytest.raises(ValueError, match="no image"):
        encoder.encode(bare)
    with pytest.raises(ValueError, match="no marker"):
        encoder.encode(bare, images=[img, img])
    with pytest.raises(ValueError, match="'role'"):
        encoder.encode([{"content": "x"}])


def test_left_padding_and_buckets(encoder):
    short = [{"role": "user", "content": "hi"}]
    img_a, img_b = _rand_image(84, 112, seed=1), _rand_image(56, 56, seed=2)
    convs = [_chat(img_a), short, _chat(img_b, "Go")]
    enc = [encoder.encode(c) for c in convs]
    lengths = [len(e.input_ids) for e in enc]
    batch = encoder(convs)
    L = batch.input_ids.shape[1]
    assert L == choose_bucket(max(lengths), encoder.buckets) and L in (32, 64, 128) and L >= max(lengths)
    assert batch.input_ids.dtype == np.int32 and batch.attention_mask.shape == (3, L)
    for row, e in enumerate(enc):
        n = len(e.input_ids)
        np.testing.assert_array_equal(batch.input_ids[row, L - n :], e.input_ids)
        assert (batch.input_ids[row, : L - n] == encoder.pad_token_id).all()
        np.testing.assert_array_equal(batch.attention_mask[row], (np.arange(L) >= L - n).astype(np.int32))
    np.testing.assert_array_equal(batch.lengths, lengths)
    assert batch.mm_token_type_ids.sum() == (6 * 8 + 4 * 4) // 4
    np.testing.assert_array_equal(batch.grid_thw, [[1, 6, 8], [1, 4, 4]])  # row order, text row has none
    np.testing.assert_array_equal(
        batch.pixel_values, np.concatenate([enc[0].pixel_values, enc[2].pixel_values])
    )
    assert encoder.batch(enc, length=100).input_ids.shape == (3, 100)
    with pytest.raises(ValueError, match="does not fit"):
        encoder.batch(enc, length=5)
    with pytest.raises(ValueError, match="largest length bucket"):
        choose_bucket(129, encoder.buckets)
    assert choose_bucket(64, (32, 64)) == 64 and choose_bucket(33, (64, 32)) == 64


def test_decode_and_eos(encoder, model_dir):
    e = encoder.encode([{"role": "user", "content": "Open Maps"}])
    assert encoder.decode(e.input_ids) == "system\nYou are a helpful assistant.\nuser\nOpen Maps\nassistant\n"
    with open(os.path.join(model_dir, "config.json")) as f:
        assert json.load(f)["image_token_id"] == encoder.image_token_id
    assert encoder.eos_token_ids == tuple(
        encoder.tokenizer.convert_tokens_to_ids(["<|im_end|>", "<|endoftext|>"])
    )
    assert encoder.tokenizer.convert_ids_to_tokens(encoder.image_token_id) == IMAGE_PAD


def test_chat_template_from_hub_json_and_missing(model_dir, tmp_path, encoder):
    import shutil

    hub = tmp_path / "hub"
    shutil.copytree(model_dir, hub)
    template = (hub / "chat_template.jinja").read_text()
    (hub / "chat_template.jinja").unlink()
    (hub / "chat_template.json").write_text(json.dumps({"chat_template": template}))  # hub Qwen2.5-VL form
    msgs = [{"role": "user", "content": "Open Maps"}]
    np.testing.assert_array_equal(
        PromptEncoder.from_pretrained(hub).encode(msgs).input_ids, encoder.encode(msgs).input_ids
    )
    (hub / "chat_template.json").unlink()
    with pytest.raises(FileNotFoundError, match="chat template"):
        PromptEncoder.from_pretrained(hub)
    with pytest.raises(FileNotFoundError, match="model directory"):
        PromptEncoder.from_pretrained(tmp_path / "nope")
