"""SFT warm start: targets in the model frame, the teacher-forced layout, log-probs vs a full forward, learning."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from navimaster_jax.actions import Action, ActionType, Direction, Domain, parse_response
from navimaster_jax.data.samples import Sample
from navimaster_jax.models import standin
from navimaster_jax.models.loading import load_pretrained
from navimaster_jax.models.positions import get_rope_index
from navimaster_jax.models.processor import CoordinateMap
from navimaster_jax.models.tokenizer import PromptEncoder
from navimaster_jax.train import sft


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = standin.write_standin(tmp_path_factory.mktemp("tiny"), "tiny", seed=0)
    model, cfg = load_pretrained(path)
    return path, model, cfg, PromptEncoder.from_pretrained(path, buckets=(128, 256))


def _sample(i: int, point=(20.0, 30.0)) -> Sample:
    # Affordance samples: the shortest template (no history), so the tests stay fast.
    rng = np.random.default_rng(i)
    image = rng.integers(0, 255, (56, 84, 3), dtype=np.uint8)
    return Sample(instruction=f"Point at the free space {i}.", history=[], image=image,
                  action=Action(ActionType.MOVETO, point=point), domain=Domain.EMBODIED, task="affordance",
                  source="test", episode_id=f"e{i}", step_index=0, thought=f"The spot {i} is free")


def test_model_frame_action_hand_computed():
    cmap = CoordinateMap((480, 216), (476, 224))  # (H, W) original → model
    a = sft.model_frame_action(Action(ActionType.CLICK, point=(108, 354)), cmap)
    assert a.point == (112.0, round(354 * 476 / 480))  # 108·224/216 = 112; 354·476/480 = 351.05 → 351
    s = sft.model_frame_action(Action(ActionType.SCROLL, point=(108, 354), end_point=(108, 170)), cmap)
    assert s.end_point == (112.0, round(170 * 476 / 480)) and s.direction is Direction.DOWN
    d = sft.model_frame_action(Action(ActionType.SCROLL, direction=Direction.LEFT), cmap)
    assert d.direction is Direction.LEFT and d.point is None
    t = sft.model_frame_action(Action(ActionType.INPUT_TEXT, text="hi"), cmap)
    assert t == Action(ActionType.INPUT_TEXT, text="hi")


def test_target_text_parses_back(tiny):
    _, _, _, enc = tiny
    s = _sample(0)
    _, cmap = sft.sample_messages(s, enc)
    text = sft.target_text(s, cmap)
    assert text.startswith("<think>The spot 0 is free</think><answer>[")
    parsed = parse_response(text)
    assert parsed.action.type is ActionType.MOVETO
    np.testing.assert_allclose(parsed.action.point, np.round(cmap.to_model(s.action.point)))


def test_target_too_long_names_sample(tiny):
    _, _, _, enc = tiny
    with pytest.raises(ValueError, match=r"\('test', 'e0', 0\).*max_target_length"):
        sft.encode_examples(enc, [_sample(0)], max_target_length=4)


def test_teacher_forced_layout_matches_decode_positions(tiny):
    _, _, cfg, enc = tiny
    ex = sft.encode_examples(enc, [_sample(0), dataclasses.replace(_sample(1), instruction="Go.")], 48)
    b = sft.teacher_forced_batch(enc, cfg, [e.prompt for e in ex], [e.target for e in ex], response_length=48)
    L = b.input_ids.shape[1] - 48
    assert b.input_ids.shape == (2, L + 48) and b.positions.shape == (3, 2, L + 48)
    for i, e in enumerate(ex):
        n = len(e.target)
        np.testing.assert_array_equal(b.responses[i, :n], e.target)
        assert b.response_mask[i].sum() == n and b.attention_mask[i, L:].sum() == n
    # Prompt positions alone, then response token s at n_valid + s + rope_delta (the sampler's rule).
    pb = enc.batch([e.prompt for e in ex], L)
    pos, delta = get_rope_index(pb.input_ids, image_token_id=cfg.image_token_id, image_grid_thw=pb.grid_thw,
                                attention_mask=pb.attention_mask, spatial_merge_size=cfg.vision.merge_size)
    np.testing.assert_array_equal(b.positions[:, :, :L], pos)
    for i, e in enumerate(ex):
        n, start = len(e.target), pb.attention_mask[i].sum() + delta[i]
        for axis in range(3):
            np.testing.assert_array_equal(b.positions[axis, i, L:L + n], start + np.arange(n))


def test_response_logprobs_equal_full_forward(tiny):
    _, model, cfg, enc = tiny
    ex = sft.encode_examples(enc, [_sample(0), _sample(1)], 48)
    b = sft.teacher_forced_batch(enc, cfg, [e.prompt for e in ex], [e.target for e in ex], response_length=48)
    graphdef, state = nnx.split(model)

    @jax.jit
    def both(state, b):
        m = nnx.merge(graphdef, state)
        logits, _ = m(b[0], b[2], b[1], m.visual(b[3], b[4]))  # (B, L+T, V): the unchunked reference
        return sft.response_logprobs(m, b), logits

    got, logits = (np.asarray(x) for x in both(state, tuple(b)))
    frozen = jax.jit(lambda st, b: sft.response_logprobs(nnx.merge(graphdef, st), b, prompt_gradient=False))
    np.testing.assert_allclose(np.asarray(frozen(state, tuple(b))), got, atol=2e-5)
    L = b.input_ids.shape[1] - 48
    logp = jax.nn.log_softmax(np.asarray(logits, np.float32)[:, L - 1:-1], -1)
    ref = np.take_along_axis(np.asarray(logp), b.responses[..., None], -1)[..., 0] * b.response_mask
    np.testing.assert_allclose(got, ref, atol=2e-5)
    assert got[b.response_mask == 0].tolist() == [0.0] * int((b.response_mask == 0).sum())


def test_sft_lowers_loss_and_raises_target_logprob(tiny):
    _, model, cfg, enc = tiny
    samples = [_sample(i, point=(20.0 + 5 * i, 30.0)) for i in range(4)]
    # prompt_gradient=False: the stand-in config's mode (test_train_sft_exports covers the full gradient).
    c = sft.SFTConfig(steps=6, batch_size=4, learning_rate=3e-3, warmup_steps=1, max_target_length=48,
                      prompt_gradient=False)
    ex = sft.encode_examples(enc, samples, 48)
    batch = sft.make_batch(enc, cfg, ex, range(4), 48)
    start = np.asarray(model.language_model.embed_tokens[...]).copy()
    trainer = sft.SFTTrainer(model, c)
    before = trainer.evaluate(batch)
    hist = [trainer.step(batch)["loss"] for _ in range(c.steps)]
    after = trainer.evaluate(batch)
    assert after["loss"] < before["loss"] - 0.5, (before, after, hist)
    assert after["target_logp_mean"] > before["target_logp_mean"] + 0.5
    assert hist[0] == pytest.approx(before["loss"], rel=1e-5)  # step 0 reports the pre-update loss
    assert trainer.trace_count == 1  # one shape, one compile
    # The caller's model is untouched: the donated params are the trainer's own copies.
    np.testing.assert_array_equal(np.asarray(model.language_model.embed_tokens[...]), start)
    # No gradient reaches the image path over the stop-gradient prompt prefill.
    vis0 = jax.tree.leaves(nnx.state(model.visual, nnx.Param))
    vis1 = jax.tree.leaves(nnx.state(trainer.model().visual, nnx.Param))
    assert all(np.array_equal(a, b) for a, b in zip(vis0, vis1))


def test_train_sft_exports_loadable_model(tiny, tmp_path):
    path, model, cfg, enc = tiny
    c = sft.SFTConfig(steps=2, batch_size=2, warmup_steps=1, max_target_length=48, log_every=1)
    lines = []
    trained, hist = sft.train_sft(model, cfg, enc, [_sample(0), _sample(1), _sample(2)], c,
                                  out_dir=tmp_path, source_dir=path, log=lines.append)
    assert len(hist) == 2 and len(lines) == 2
    assert (tmp_path / "metrics.jsonl").read_text().count("\n") == 2
    reloaded, _ = load_pretrained(tmp_path / "model")
    w = trained.language_model.embed_tokens[...]
    np.testing.assert_array_equal(np.asarray(reloaded.language_model.embed_tokens[...]), np.asarray(w))
    assert (tmp_path / "model" / "tokenizer.json").is_file()
    assert not jnp.array_equal(w, model.language_model.embed_tokens[...])


def test_schedule_groups_one_shape_per_batch(tiny):
    _, _, _, enc = tiny
    ex = sft.encode_examples(enc, [_sample(0), _sample(1), dataclasses.replace(
        _sample(2), image=np.zeros((112, 56, 3), np.uint8))], 48)
    groups = sft.batch_groups(ex, enc)
    assert sorted(len(v) for v in groups.values()) == [1, 2]
    sched = sft.batch_schedule(groups, 2, 10, seed=0)
    assert len(sched) == 10 and all(len(b) == 2 for b in sched)
    for b in sched:
        assert len({ex[i].prompt.grid_thw.tobytes() for i in b}) == 1


@pytest.mark.parametrize("field,value,match", [
    ("steps", 0, "config.sft.steps"), ("batch_size", 1.5, "config.sft.batch_size"),
    ("learning_rate", -1.0, "config.sft.learning_rate"), ("max_grad_norm", 0.0, "max_grad_norm"),
])
def test_bad_config_named(field, value, match):
    with pytest.raises(ValueError, match=match):
        sft.SFTConfig(**{field: value})


def test_unknown_config_key_named():
    with pytest.raises(ValueError, match=r"config.sft: unknown key\(s\) \['stepz'\]"):
        sft.SFTConfig.from_config({"enabled": True, "stepz": 3})
    assert sft.SFTConfig.from_config({"enabled": True, "steps": 3}).steps == 3


def test_empty_training_set(tiny):
    _, model, cfg, enc = tiny
    with pytest.raises(ValueError, match="no training samples"):
        sft.train_sft(model, cfg, enc, [], sft.SFTConfig())

