"""Installs navimaster_jax. `make venv` runs `pip install -e '.[test]'` into .venv."""

from setuptools import find_packages, setup

setup(
    name="navimaster_jax",
    version="0.1.0",
    description="NaviMaster in JAX/Flax: one VLM policy for GUI and embodied navigation, trained with GRPO.",
    python_requires=">=3.11,<3.14",
    packages=find_packages(include=["navimaster_jax", "navimaster_jax.*"]),
    install_requires=[
        "jax>=0.10.2,<0.13",
        "jaxlib>=0.10.2,<0.13",
        "flax>=0.12.8,<0.13",
        "optax>=0.2.8,<0.3",
        "orbax-checkpoint>=0.12.8,<0.13",
        "numpy>=2.0,<3",
        "ml_dtypes>=0.5",
        "transformers>=5.0,<6",
        "tokenizers>=0.22,<0.24",
        "jinja2>=3.1,<4",  # transformers' apply_chat_template (the prompt encoder); torch brought it before
        "safetensors>=0.5,<0.9",
        "einops>=0.8,<0.9",
        "tensorboardX>=2.6,<3",
        "absl-py>=2.1,<3",
        "ml_collections>=1.0,<2",
        "pillow>=11,<14",
        "tqdm>=4.66,<5",
        "matplotlib>=3.9,<4",
        # data/thought_client.py; 3.69 is the first with the on_retry / on_call_finished hooks it uses
        "openai>=3.69.1,<4",
        # data/loaders/parquet.py: the NaviMaster / GUI-R1 parquets as released
        "pyarrow>=18,<27",
        # data/loaders/tfrecord.py: tf.train.Example records of AndroidControl's TFRecord shards
        "protobuf>=5,<8",
    ],
    extras_require={
        # torch is only a test oracle (transformers' PyTorch model); the library never imports it.
        "test": [
            "torch==2.13.0",
            "pytest>=8,<10",
            "hypothesis>=6.100,<7",
            "pytest-xdist>=3.5,<4",
            "ruff>=0.6,<0.18",
        ],
        # experiments/bench_grpo_step.py's optional TRL side (GRPOTrainer); same torch pin as the tests.
        "bench": [
            "torch==2.13.0",
            "trl>=1.16,<1.17",
        ],
    },
)
