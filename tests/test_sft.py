"""SFT warm start: targets in the model frame, the batch layout, the loss against the one-row oracle, learning."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from oracles import separate_inputs, separate_logprobs

from navimaster_jax import schema, sft
from navimaster_jax.actions import Action, ActionType, Direction, Domain, parse_response
from navimaster_jax.data.prompts import policy_prompt
from navimaster_jax.data.samples import Sample
from navimaster_jax.models import standin
from navimaster_jax.models.loading import load_pretrained
from navimaster_jax.models.positions import get_rope_index
from navimaster_jax.models.processor import CoordinateMap
from navimaster_jax.models.tokenizer import PromptEncoder


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = standin.write_standin(tmp_path_factory.mktemp("tiny"), "tiny", seed=0)
    model, cfg = load_pretrained(path)
    return path, model, cfg, PromptEncoder.from_pretrained(path, buckets=(128, 256))


def _sample(i: int, point=(20.0, 30.0)) -> Sample:
    # Affordance samples: the shortest template (no history), so the tests stay fast.
    rng = np.random.default_rng(i)
    image = rng.integers(0, 255, (56, 84, 3), dtype=np.uint8)
    return Sample(
        instruction=f"Point at the free space {i}.",
        history=[],
        image=image,
        action=Action(ActionType.MOVETO, point=point),
        domain=Domain.EMBODIED,
        task="affordance",
        source="test",
        episode_id=f"e{i}",
        step_index=0,
        thought=f"The spot {i} is free",
    )


def test_target_text_in_the_model_frame_hand_computed():
    cmap = CoordinateMap((480, 216), (476, 224))  # (H, W) original → model
    s = dataclasses.replace(_sample(0), action=Action(ActionType.CLICK, point=(108, 354)))
    # 108·224/216 = 112; 354·476/480 = 351.05 → 351
    assert (
        sft.target_text(s, cmap)
        == '<think>The spot 0 is free</think><answer>[{"action": "click", "point": [112, 351]}]</answer>'
    )
    scroll = dataclasses.replace(s, action=Action(ActionType.SCROLL, point=(108, 354), end_point=(108, 170)))
    a = parse_response(sft.target_text(scroll, cmap)).action
    assert a.end_point == (112.0, round(170 * 476 / 480)) and a.direction is Direction.DOWN
    bare = dataclasses.replace(s, action=Action(ActionType.SCROLL, direction=Direction.LEFT))
    assert parse_response(sft.target_text(bare, cmap)).action == Action(
        ActionType.SCROLL, direction=Direction.LEFT
    )


def test_target_text_parses_back(tiny):
    _, _, _, enc = tiny
    s = _sample(0)
    _, cmap = policy_prompt(s, enc.image_processor)
    text = sft.target_text(s, cmap)
    assert text.startswith("<think>The spot 0 is free</think><answer>[")
    parsed = parse_response(text)
    assert parsed.action.type is ActionType.MOVETO
    np.testing.assert_allclose(parsed.action.point, np.round(cmap.to_model(s.action.point)))


def test_target_too_long_names_sample(tiny):
    _, _, _, enc = tiny
    with pytest.raises(ValueError, match=r"\('test', 'e0', 0\).*max_target_length"):
        sft.encode_examples(enc, [_sample(0)], max_target_length=4)


def test_batch_layout_matches_decode_positions(tiny):
    """A batch is P prompts × G = 1 target, right-padded to T; target token s sits at n_valid + s + rope_delta
    (the sampler's rule)."""
    _, _, cfg, enc = tiny
    ex = sft.encode_examples(enc, [_sample(0), dataclasses.replace(_sample(1), instruction="Go.")], 48)
    b = sft.make_batch(enc, cfg, ex, [0, 1], 48)
    assert b.tokens.shape == (2, 1, 48) and b.mask.shape == (2, 1, 48)
    for i, e in enumerate(ex):
        n = len(e.target)
        np.testing.assert_array_equal(b.tokens[i, 0, :n], e.target)
        assert b.mask[i, 0].sum() == n and (b.tokens[i, 0, n:] == enc.pad_token_id).all()
    pb = enc.batch([e.prompt for e in ex])
    pos, delta = get_rope_index(
        pb.input_ids,
        image_token_id=cfg.image_token_id,
        image_grid_thw=pb.grid_thw,
        attention_mask=pb.attention_mask,
        spatial_merge_size=cfg.vision.merge_size,
    )
    np.testing.assert_array_equal(b.positions, pos)
    np.testing.assert_array_equal(b.start, pb.attention_mask.sum(1) + np.asarray(delta).reshape(-1))


@pytest.mark.slow
@pytest.mark.parametrize("prompt_gradient", [True, False])
def test_loss_equals_the_one_row_oracle(tiny, prompt_gradient):
    """The SFT loss = −token-mean log π of the targets after a plain causal forward of [prompt | target]."""
    _, model, cfg, enc = tiny
    ex = sft.encode_examples(enc, [_sample(0), _sample(1)], 48)
    b = sft.make_batch(enc, cfg, ex, [0, 1], 48)
    graphdef, state = nnx.split(model)
    rows = [
        int(np.prod(e.prompt.grid_thw, axis=1).sum()) // cfg.vision.merge_size**2 for e in ex
    ]  # image rows

    ref_inputs = separate_inputs(b, rows)

    @jax.jit
    def both(state, b, ref_inputs):
        m = nnx.merge(graphdef, state)
        return sft.sft_loss(m, b, prompt_gradient=prompt_gradient)[0], separate_logprobs(m, ref_inputs)

    loss, ref = both(state, b, ref_inputs)
    mask = b.mask.reshape(2, 48)
    np.testing.assert_allclose(float(loss), -float((np.asarray(ref) * mask).sum() / mask.sum()), rtol=1e-5)


@pytest.mark.slow
def test_sft_lowers_loss_and_raises_target_logprob(tiny):
    _, model, cfg, enc = tiny
    samples = [_sample(i, point=(20.0 + 5 * i, 30.0)) for i in range(4)]
    # prompt_gradient=False: the stand-in config's mode (test_train_sft_exports_and_resumes: the full gradient).
    c = sft.SFTConfig(
        steps=6, batch_size=4, learning_rate=3e-3, warmup_steps=1, max_target_length=48, prompt_gradient=False
    )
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


def test_schedule_groups_one_shape_per_batch(tiny):
    _, _, _, enc = tiny
    ex = sft.encode_examples(
        enc,
        [_sample(0), _sample(1), dataclasses.replace(_sample(2), image=np.zeros((112, 56, 3), np.uint8))],
        48,
    )
    groups = sft.batch_groups(ex, enc)
    assert sorted(len(v) for v in groups.values()) == [1, 2]
    sched = sft.batch_schedule(groups, 2, 10, seed=0)
    assert len(sched) == 10 and all(len(b) == 2 for b in sched)
    for b in sched:
        assert len({ex[i].prompt.grid_thw.tobytes() for i in b}) == 1


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("steps", 0, r"config\.sft\.steps must be ≥ 1"),
        ("batch_size", 1.5, r"config\.sft\.batch_size must be an integer"),
        ("learning_rate", -1.0, r"config\.sft\.learning_rate must be > 0"),
        ("max_grad_norm", 0.0, r"config\.sft\.max_grad_norm must be > 0"),
        ("stepz", 3, r"config\.sft\.stepz: unknown field; did you mean 'steps'\?"),
    ],
)
def test_bad_config_named(field, value, match):
    with pytest.raises(ValueError, match=match):
        schema.from_config(sft.SFTConfig, {field: value}, path="config.sft")
    assert schema.from_config(sft.SFTConfig, {"steps": 3}, path="config.sft").steps == 3


def test_optimizer_is_the_trainers_cosine_schedule():
    """SFT trains with train/state.make_optimizer: warm-up, then cosine from the peak to 10 % of it."""
    c = sft.SFTConfig(steps=20, learning_rate=1e-3, warmup_steps=5)
    o = sft.optim_config(c)
    assert (o.schedule, o.warmup_steps, o.end_learning_rate) == ("cosine", 5, pytest.approx(1e-4))
    from navimaster_jax.train.state import learning_rate_schedule

    sched = learning_rate_schedule(o, c.steps)
    assert (
        float(sched(0)) == 0.0
        and float(sched(5)) == pytest.approx(1e-3)
        and float(sched(20)) == pytest.approx(1e-4)
    )


def test_empty_training_set(tiny):
    _, model, cfg, enc = tiny
    with pytest.raises(ValueError, match="no training samples"):
        sft.train_sft(model, cfg, enc, [], sft.SFTConfig())


class _Interrupted(Exception):
    pass


@pytest.mark.slow
def test_train_sft_exports_and_resumes_bit_exactly(tiny, tmp_path):  # 3 runs, 1 compile
    """An uninterrupted run exports a loadable model with its metrics. Another, killed after step 4
    (checkpoints every 2 steps), resumes at step 4 when rerun into the same directory, cuts metrics.jsonl
    back to the checkpoint, and ends with the first run's parameters and losses; a rerun with another seed
    is refused, naming the field."""
    path, model, cfg, enc = tiny
    samples = [_sample(i, point=(20.0 + 5 * i, 30.0)) for i in range(5)]
    c = sft.SFTConfig(
        steps=6, batch_size=2, warmup_steps=1, max_target_length=48, log_every=1, checkpoint_every=2,
    )  # fmt: skip
    a = tmp_path / "a"
    straight, hist = sft.train_sft(
        model, cfg, enc, samples, c, out_dir=a, source_dir=path, log=lambda _: None
    )
    assert [h["step"] for h in hist] == list(range(6))
    assert (a / "metrics.jsonl").read_text().count("\n") == 6
    reloaded, _ = load_pretrained(a / "model")
    w = straight.language_model.embed_tokens[...]
    np.testing.assert_array_equal(np.asarray(reloaded.language_model.embed_tokens[...]), np.asarray(w))
    assert (a / "model" / "tokenizer.json").is_file()
    assert not jnp.array_equal(w, model.language_model.embed_tokens[...])

    def die_after_step_4(line):
        if line.startswith("sft step    4/"):  # step 4 ran and wrote its metrics line; the checkpoint is at 4
            raise _Interrupted

    with pytest.raises(_Interrupted):
        sft.train_sft(model, cfg, enc, samples, c, out_dir=tmp_path / "b", log=die_after_step_4)
    assert (tmp_path / "b" / "metrics.jsonl").read_text().count("\n") == 5
    lines = []
    resumed, hist_b = sft.train_sft(model, cfg, enc, samples, c, out_dir=tmp_path / "b", log=lines.append)
    assert lines[0].startswith("sft: resumed at step 4/6")
    assert [h["step"] for h in hist_b] == list(range(6))
    assert [h["loss"] for h in hist_b] == [h["loss"] for h in hist]
    assert (tmp_path / "b" / "metrics.jsonl").read_text().count("\n") == 6
    for a, b in zip(
        jax.tree.leaves(nnx.state(straight, nnx.Param)), jax.tree.leaves(nnx.state(resumed, nnx.Param))
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = dataclasses.replace(c, seed=1)
    with pytest.raises(ValueError, match=r"checkpoint was written by a run with seed=0, this run has seed=1"):
        sft.train_sft(model, cfg, enc, samples, other, out_dir=tmp_path / "b", log=lambda _: None)


def test_checkpoint_every_must_be_positive():
    with pytest.raises(ValueError, match=r"checkpoint_every must be None \(off\) or ≥ 1, got 0"):
        sft.SFTConfig(checkpoint_every=0)
