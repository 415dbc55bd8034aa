"""Qwen2.5-VL special tokens, chat template, and prompt encoding: chat messages with images → input_ids,
attention mask, pixel_values, grid_thw, left-padded to a length bucket.

Encoding equals transformers' `Qwen2_5_VLProcessor` (apply_chat_template, then each `<|image_pad|>`
expanded to t·h·w / merge² copies). The tokenizer is whatever `AutoTokenizer` loads from the model
directory (a real Qwen checkout or a stand-in from `standin.py`); transformers is imported only there.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from navimaster_jax.models.processor import CoordinateMap, ImageProcessor, ProcessedImage, concat_images

ENDOFTEXT = "<|endoftext|>"
IM_START = "<|im_start|>"
IM_END = "<|im_end|>"
VISION_START = "<|vision_start|>"
VISION_END = "<|vision_end|>"
VISION_PAD = "<|vision_pad|>"
IMAGE_PAD = "<|image_pad|>"
VIDEO_PAD = "<|video_pad|>"
#: Qwen2.5-VL special tokens in their hub order (ids 151643..151656 in the real tokenizer).
SPECIAL_TOKENS = (
    ENDOFTEXT,
    IM_START,
    IM_END,
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    VISION_START,
    VISION_END,
    VISION_PAD,
    IMAGE_PAD,
    VIDEO_PAD,
)

#: The Qwen2-VL / Qwen2.5-VL hub chat template (default system turn, image/video parts, add_vision_id).
QWEN2_VL_CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


DEFAULT_BUCKETS = (64, 128, 256, 512, 1024, 2048, 4096, 8192)


def choose_bucket(length: int, buckets: Sequence[int]) -> int:
    """The smallest bucket ≥ length.

    Raises:
      ValueError: if length exceeds the largest bucket (truncation is the sample builder's job).
    """
    for b in sorted(buckets):
        if b >= length:
            return b
    raise ValueError(f"prompt of {length} tokens exceeds the largest length bucket {max(buckets)}")


_QWEN2_TOKENIZERS = ("Qwen2Tokenizer", "Qwen2TokenizerFast")


class EncodedPrompt(NamedTuple):
    """One prompt with image tokens expanded, before batching."""

    input_ids: np.ndarray  # (L,) int32
    pixel_values: np.ndarray  # (P, 1176) float32, this prompt's images concatenated
    grid_thw: np.ndarray  # (n, 3) int64
    coords: tuple[CoordinateMap, ...]  # one per image, in prompt order


class PromptBatch(NamedTuple):
    """Left-padded model inputs. Images of row 0 come first in pixel_values, then row 1's, ... (the order
    in which the model scatters image embeddings into `<|image_pad|>` slots)."""

    input_ids: np.ndarray  # (B, L) int32, pads = pad_token_id
    attention_mask: np.ndarray  # (B, L) int32, 0 on left pads
    mm_token_type_ids: np.ndarray  # (B, L) int32, 1 on image tokens
    pixel_values: np.ndarray  # (ΣP, 1176) float32
    grid_thw: np.ndarray  # (n_images, 3) int64
    lengths: np.ndarray  # (B,) int32, unpadded prompt lengths
    coords: tuple[tuple[CoordinateMap, ...], ...]  # per row, per image


def load_chat_template(path: str, tokenizer: Any) -> str:
    # transformers 5 puts it in chat_template.jinja; hub Qwen2.5-VL in tokenizer_config.json / chat_template.json.
    if getattr(tokenizer, "chat_template", None):
        return tokenizer.chat_template
    jinja, js = os.path.join(path, "chat_template.jinja"), os.path.join(path, "chat_template.json")
    if os.path.isfile(jinja):
        with open(jinja) as f:
            return f.read()
    if os.path.isfile(js):
        with open(js) as f:
            return json.load(f)["chat_template"]
    raise FileNotFoundError(f"{path}: no chat template (tokenizer_config.json, chat_template.jinja or .json)")


#: The model directory's prompt-style file: {"style": "paper" | "compact"} (absent: "paper").
PROMPT_STYLE_FILE = "navimaster_prompt.json"
#: The styles data/prompts.py writes (tests/test_samples.py checks the two lists agree).
KNOWN_PROMPT_STYLES = ("paper", "compact")


def read_prompt_style(path: str | os.PathLike) -> str:
    """The prompt style a model directory declares in PROMPT_STYLE_FILE, "paper" when it has none.

    Raises:
      ValueError: the file is not JSON with a known "style", naming the file.
    """
    f = os.path.join(os.fspath(path), PROMPT_STYLE_FILE)
    if not os.path.isfile(f):
        return "paper"
    try:
        with open(f) as fh:
            style = json.load(fh).get("style")
    except (OSError, ValueError, AttributeError) as e:
        raise ValueError(f"{f}: not a JSON object with a 'style' ({e})") from None
    if style not in KNOWN_PROMPT_STYLES:
        raise ValueError(f"{f}: 'style' must be one of {KNOWN_PROMPT_STYLES}, got {style!r}")
    return style


def write_prompt_style(path: str | os.PathLike, style: str) -> None:
    """Declares a model directory's prompt style (see read_prompt_style)."""
    if style not in KNOWN_PROMPT_STYLES:
        raise ValueError(f"prompt style must be one of {KNOWN_PROMPT_STYLES}, got {style!r}")
    with open(os.path.join(os.fspath(path), PROMPT_STYLE_FILE), "w") as fh:
        json.dump({"style": style}, fh)
        fh.write("\n")


def eos_token_ids(path: str | os.PathLike, tokenizer: Any = None) -> tuple[int, ...]:
    """End-of-sequence ids from generation_config.json (int or list), else the tokenizer's eos."""
    file = os.path.join(os.fspath(path), "generation_config.json")
    if os.path.isfile(file):
        with open(file) as f:
            eos = json.load(f).get("eos_token_id")
        if eos is not None:
            return tuple(eos) if isinstance(eos, list) else (int(eos),)
    if tokenizer is not None and tokenizer.eos_token_id is not None:
        return (int(tokenizer.eos_token_id),)
    raise ValueError(f"{file}: no eos_token_id and no tokenizer eos token")


class PromptEncoder:
    """Chat messages with images → model-ready arrays, identical to transformers' Qwen2.5-VL processor.

    Messages use the HF form: `[{"role": "user", "content": [{"type": "image", "image": img},
    {"type": "text", "text": "..."}]}]`, or a plain string content for text-only turns. `img` is a PIL image,
    a uint8 (H, W, 3) array, or an already `ProcessedImage` (so G rollouts of one prompt process it once).
    The template renders one `<|vision_start|><|image_pad|><|vision_end|>` per image; the pad is expanded
    to t·h·w / merge² ids in id space, which equals transformers' expansion of the text (special tokens
    split the text, so the surrounding tokens do not change).
    """

    def __init__(
        self,
        tokenizer: Any,
        image_processor: ImageProcessor,
        chat_template: str | None = None,
        buckets: Sequence[int] = DEFAULT_BUCKETS,
        eos_ids: Sequence[int] | None = None,
        prompt_style: str = "paper",
    ):
        self.tokenizer = tokenizer
        # How data/prompts.py words this model's prompts ("paper" | "compact"), a property of the model
        # like its chat template (PROMPT_STYLE_FILE in the model directory).
        self.prompt_style = prompt_style
        self.image_processor = image_processor
        self.chat_template = (
            chat_template or getattr(tokenizer, "chat_template", None) or QWEN2_VL_CHAT_TEMPLATE
        )
        self.buckets = tuple(sorted(int(b) for b in buckets))
        if not self.buckets or self.buckets[0] <= 0:
            raise ValueError(f"length buckets must be positive ints, got {buckets!r}")
        self.image_token_id = self._token_id(IMAGE_PAD)
        self.pad_token_id = (
            tokenizer.pad_token_id if tokenizer.pad_token_id is not None else self._token_id(ENDOFTEXT)
        )
        self.eos_token_ids = tuple(eos_ids) if eos_ids is not None else (self._token_id(IM_END),)

    def _token_id(self, token: str) -> int:
        tid = self.tokenizer.convert_tokens_to_ids(token)
        if (
            tid is None
            or tid == self.tokenizer.unk_token_id
            or self.tokenizer.convert_ids_to_tokens(tid) != token
        ):
            raise ValueError(f"tokenizer has no {token!r} token")
        return int(tid)

    @classmethod
    def from_pretrained(
        cls,
        path: str | os.PathLike,
        buckets: Sequence[int] = DEFAULT_BUCKETS,
        min_pixels: int | None = None,
        max_pixels: int | None = None,
    ) -> PromptEncoder:
        """Tokenizer, chat template, image processor and eos ids from one HF directory.

        The tokenizer is the class tokenizer_config.json declares; Qwen2.5-VL / Qwen2-VL checkouts and the
        stand-ins declare Qwen2Tokenizer, which is loaded directly (AutoTokenizer would resolve to it too,
        but its module imports torch: ≈210 MB of RSS in a JAX process that never uses it); other tokenizers
        go through AutoTokenizer.

        Args:
          path: model directory.
          buckets: allowed padded prompt lengths.
          min_pixels, max_pixels: override preprocessor_config.json's bounds when given.
        """
        path = os.fspath(path)
        if not os.path.isdir(path):
            raise FileNotFoundError(f"model directory not found: {path}")
        cfg_file = os.path.join(path, "tokenizer_config.json")
        name = None
        if os.path.isfile(cfg_file):
            with open(cfg_file) as f:
                name = json.load(f).get("tokenizer_class")
        if name in _QWEN2_TOKENIZERS:
            from transformers.models.qwen2.tokenization_qwen2 import Qwen2Tokenizer  # torch-free import path

            tokenizer = Qwen2Tokenizer.from_pretrained(path)
        else:
            from transformers import AutoTokenizer  # deferred: importing transformers costs ~1 s

            tokenizer = AutoTokenizer.from_pretrained(path)
        return cls(
            tokenizer,
            ImageProcessor.from_pretrained(path, min_pixels=min_pixels, max_pixels=max_pixels),
            chat_template=load_chat_template(path, tokenizer),
            buckets=buckets,
            eos_ids=eos_token_ids(path, tokenizer),
            prompt_style=read_prompt_style(path),
        )

    def render(
        self,
        messages: Sequence[Mapping[str, Any]],
        images: Sequence[Any] = (),
        add_generation_prompt: bool = True,
    ) -> tuple[str, list]:
        """The chat-template text (one image pad per image) and the images in order of appearance.

        Args:
          messages: HF chat messages. An image part carries its image in "image", or is a bare
            `{"type": "image"}` marker filled from `images` in order.
          images: images for the bare markers.
          add_generation_prompt: end with the `<|im_start|>assistant\n` header.
        """
        found, clean, supplied = [], [], list(images)
        for i, msg in enumerate(messages):
            if "role" not in msg or "content" not in msg:
                raise ValueError(f"message {i} needs 'role' and 'content', got keys {sorted(msg)}")
            content = msg["content"]
            if not isinstance(content, str):
                parts = []
                for part in content:
                    if part.get("type") == "image" or "image" in part:
                        if part.get("image") is not None:
                            found.append(part["image"])
                        elif supplied:
                            found.append(supplied.pop(0))
                        else:
                            raise ValueError(f"message {i}: image marker with no image (pass images=[...])")
                        part = {"type": "image"}  # the template only needs the marker
                    parts.append(part)
                content = parts
            clean.append({**msg, "content": content})
        if supplied:
            raise ValueError(f"{len(supplied)} image(s) passed but the messages have no marker for them")
        text = self.tokenizer.apply_chat_template(
            clean,
            chat_template=self.chat_template,
            tokenize=False,
            add_generation_prompt=add_generation_prompt,
        )
        return text, found

    def _template_ids(self, text: str, n_images: int) -> tuple[np.ndarray, np.ndarray]:
        ids = np.asarray(self.tokenizer(text, add_special_tokens=False)["input_ids"], dtype=np.int32)
        slots = np.flatnonzero(ids == self.image_token_id)
        if len(slots) != n_images:
            raise ValueError(f"chat template produced {len(slots)} image placeholders for {n_images} images")
        return ids, slots

    def encode(
        self,
        messages: Sequence[Mapping[str, Any]],
        images: Sequence[Any] = (),
        add_generation_prompt: bool = True,
    ) -> EncodedPrompt:
        """One conversation → EncodedPrompt (image tokens expanded, images preprocessed).

        Images may be PIL images, uint8 arrays or `ProcessedImage`s (reused as they are).
        """
        text, found = self.render(messages, images, add_generation_prompt)
        done = [im if isinstance(im, ProcessedImage) else self.image_processor.preprocess(im) for im in found]
        ids, slots = self._template_ids(text, len(done))
        repeats = np.ones(len(ids), np.int64)
        repeats[slots] = [im.num_tokens(self.image_processor.config.merge_size) for im in done]
        pv, grid, coords = concat_images(done, self.image_processor.config.patch_dim)
        return EncodedPrompt(np.repeat(ids, repeats), pv, grid, tuple(coords))

    def count_tokens(
        self,
        messages: Sequence[Mapping[str, Any]],
        image_sizes: Sequence[tuple[int, int]] = (),
        add_generation_prompt: bool = True,
    ) -> int:
        """Prompt length in tokens (image tokens included) without processing any pixels.

        Args:
          messages: as for `encode`, with bare image markers.
          image_sizes: (height, width) of the ORIGINAL image for each marker, in order.
        """
        text, _ = self.render(messages, [None] * len(image_sizes), add_generation_prompt)
        ids, _ = self._template_ids(text, len(image_sizes))
        return (
            len(ids) - len(image_sizes) + sum(self.image_processor.num_tokens(h, w) for h, w in image_sizes)
        )

    def batch(self, prompts: Sequence[EncodedPrompt], length: int | None = None) -> PromptBatch:
        """Left-pads prompts to `length`, or to the bucket of the longest prompt."""
        if not prompts:
            raise ValueError("cannot batch zero prompts")
        lengths = np.array([len(p.input_ids) for p in prompts], np.int32)
        L = choose_bucket(int(lengths.max()), self.buckets) if length is None else int(length)
        if lengths.max() > L:
            raise ValueError(f"prompt of {lengths.max()} tokens does not fit length {L}")
        ids = np.full((len(prompts), L), self.pad_token_id, np.int32)  # (B, L)
        mask = np.zeros((len(prompts), L), np.int32)
        for row, p in enumerate(prompts):
            ids[row, L - len(p.input_ids) :] = p.input_ids
            mask[row, L - len(p.input_ids) :] = 1
        mm = ((ids == self.image_token_id) & (mask == 1)).astype(np.int32)
        pv = np.concatenate([p.pixel_values for p in prompts], axis=0)
        grid = np.concatenate([p.grid_thw for p in prompts], axis=0)
        return PromptBatch(ids, mask, mm, pv, grid, lengths, tuple(p.coords for p in prompts))

    def __call__(
        self,
        conversations: Sequence[Sequence[Mapping[str, Any]]],
        images: Sequence[Sequence[Any]] | None = None,
        add_generation_prompt: bool = True,
        length: int | None = None,
    ) -> PromptBatch:
        """Encodes and batches several conversations (`images[b]` fills conversation b's bare markers)."""
        images = images if images is not None else [()] * len(conversations)
        if len(images) != len(conversations):
            raise ValueError(f"{len(images)} image lists for {len(conversations)} conversations")
        encoded = [self.encode(c, im, add_generation_prompt) for c, im in zip(conversations, images)]
        return self.batch(encoded, length)

    def decode(self, ids: Sequence[int], skip_special_tokens: bool = True) -> str:
        """Token ids → text (special tokens dropped by default, as the reward sees responses)."""
        return self.tokenizer.decode(list(map(int, ids)), skip_special_tokens=skip_special_tokens)
