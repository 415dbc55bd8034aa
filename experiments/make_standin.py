r"""Writes a CPU stand-in Qwen2.5-VL model directory (random weights, offline tokenizer).

  python experiments/make_standin.py --preset=standin --out=runs/standin [--seed=0]
  python experiments/make_standin.py --preset=tiny --out=/tmp/tiny

The directory loads like a hub checkout: `navimaster_jax.models.loading.load_pretrained(out)`,
`transformers.AutoTokenizer.from_pretrained(out)`, `Qwen2_5_VLForConditionalGeneration.from_pretrained(out)`.
"""

from absl import app, flags

from navimaster_jax.models import standin

_PRESET = flags.DEFINE_enum("preset", "standin", sorted(standin.PRESETS), "Stand-in size preset.")
_OUT = flags.DEFINE_string("out", None, "Output directory.", required=True)
_SEED = flags.DEFINE_integer("seed", 0, "Weight seed (the tokenizer does not depend on it).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    out = standin.write_standin(_OUT.value, _PRESET.value, _SEED.value)
    n = standin.num_parameters(standin.get_preset(_PRESET.value))
    print(f"wrote {_PRESET.value} stand-in ({n:,} parameters, seed {_SEED.value}) to {out}")


if __name__ == "__main__":
    app.run(main)
