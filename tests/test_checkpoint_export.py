"""Any training checkpoint can be evaluated: export_checkpoint writes its policy as an HF directory."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from navimaster_jax.eval.agents import _checkpoint_as_model
from navimaster_jax.models.loading import load_pretrained
from navimaster_jax.models.standin import write_standin
from navimaster_jax.train.checkpoint import Checkpointer, export_checkpoint
from navimaster_jax.train.state import create_state


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    base = write_standin(str(root / "base"), preset="tiny", seed=0)
    model, _ = load_pretrained(base)
    _, params = nnx.split(model)
    moved = jax.tree.map(lambda x: x + jnp.asarray(0.5, x.dtype), params)  # a "trained" policy
    state = create_state(moved, optax.adamw(1e-3), seed=0)
    run = root / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"model_path": base, "seed": 0}))
    ck = Checkpointer(run, keep=2)
    ck.save(7, state, {"note": "test"})
    ck.close()
    return run, base, moved


@pytest.mark.slow
def test_export_checkpoint_gives_the_checkpointed_parameters(run, tmp_path):
    run_dir, base, moved = run
    out = export_checkpoint(run_dir, tmp_path / "hf")
    model, _ = load_pretrained(out)
    _, got = nnx.split(model)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(moved)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert (tmp_path / "hf" / "tokenizer.json").is_file()  # tokenizer/processor copied from the base model
    # --policy accepts the run dir (latest checkpoint) and RUN/checkpoints/<step>.
    for spec in (str(run_dir), str(run_dir / "checkpoints" / "7")):
        assert json.loads(open(f"{_checkpoint_as_model(spec)}/config.json").read())["model_type"]
    assert _checkpoint_as_model(base) == base  # a model directory is used as it is


def test_export_checkpoint_errors_name_the_problem(run, tmp_path):
    run_dir, _, _ = run
    with pytest.raises(FileNotFoundError, match="no checkpoint 3"):
        export_checkpoint(run_dir, tmp_path / "x", step=3)
    with pytest.raises(FileNotFoundError, match="not a training workdir"):
        export_checkpoint(tmp_path, tmp_path / "y")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({"model_path": str(tmp_path / "gone")}))
    with pytest.raises(FileNotFoundError, match="base model"):
        export_checkpoint(bad, tmp_path / "z")
