"""Qwen2-VL / Qwen2.5-VL image preprocessing in numpy + PIL, and the original ↔ model coordinate map.

Reproduces transformers' `Qwen2VLImageProcessorPil` (5.27) exactly, with no torch at run time:
convert to RGB (alpha composited onto white) → `smart_resize` to multiples of patch·merge (28) →
bicubic PIL resize on uint8 → ×rescale_factor in float64, then float32 → (x − CLIP mean) / CLIP std in
float32 → patchify with the temporal axis duplicated → rows of C·T·P·P = 1176 values.

Row order of `pixel_values` per image is (h_block, w_block, h_in, w_in): each 4 consecutive rows are one
2×2 merge block in raster order, which is what the vision tower expects. Several images concatenate
along rows, in order.

Coordinate frame (DESIGN.md "one coordinate frame"): ground truth lives in pixels of the ORIGINAL
observation, the model answers in pixels of the RESIZED image it was shown. `CoordinateMap` converts both
ways with separate x and y scales, as continuous coordinates: x_model = x_orig · W'/W, y_model = y_orig · H'/H.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from einops import rearrange
from PIL import Image

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
PREPROCESSOR_FILE = "preprocessor_config.json"
MAX_ASPECT_RATIO = 200

ImageLike = Image.Image | np.ndarray


def smart_resize(
    height: int, width: int, factor: int = 28, min_pixels: int = 56 * 56, max_pixels: int = 28 * 28 * 1280
) -> tuple[int, int]:
    """Target (height, width): multiples of `factor`, pixel count in [min_pixels, max_pixels], aspect kept.

    Same arithmetic as transformers' `smart_resize`, including Python's half-to-even `round`
    (smart_resize(42, 70) == (56, 56) because 70/28 = 2.5 rounds to 2).

    Args:
      height, width: original image size in pixels.
      factor: patch_size · merge_size.
      min_pixels, max_pixels: bounds on the resized pixel count.

    Returns:
      (resized_height, resized_width).

    Raises:
      ValueError: if the aspect ratio exceeds 200 (transformers' message) or a size is not positive.
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got height={height}, width={width}")
    if max(height, width) / min(height, width) > MAX_ASPECT_RATIO:
        raise ValueError(
            f"absolute aspect ratio must be smaller than {MAX_ASPECT_RATIO}, got {max(height, width) / min(height, width)}"
        )
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


@dataclasses.dataclass(frozen=True)
class CoordinateMap:
    """Maps pixel coordinates between the original image and the resized image the model sees.

    Points are arrays whose last axis holds interleaved (x, y) pairs: a point (2,), a box or a scroll
    (x1, y1, x2, y2) (4,), or any (..., 2k). x scales by W'/W and y by H'/H separately.

    Attributes:
      original_size: (height, width) of the original observation.
      model_size: (height, width) after smart_resize.
    """

    original_size: tuple[int, int]
    model_size: tuple[int, int]

    @property
    def scale_xy(self) -> tuple[float, float]:
        """(sx, sy) with x_model = sx · x_orig and y_model = sy · y_orig."""
        (h, w), (mh, mw) = self.original_size, self.model_size
        return mw / w, mh / h

    def _apply(self, points: Any, sx: float, sy: float) -> np.ndarray:
        arr = np.asarray(points, dtype=np.float64)
        if arr.ndim == 0 or arr.shape[-1] % 2:
            raise ValueError(
                f"points must have an even last axis of interleaved (x, y), got shape {arr.shape}"
            )
        scale = np.tile(np.array([sx, sy]), arr.shape[-1] // 2)  # (2k,)
        return arr * scale

    def to_model(self, points: Any) -> np.ndarray:
        """Original-image pixels → model-image pixels (float64, same shape)."""
        sx, sy = self.scale_xy
        return self._apply(points, sx, sy)

    def to_original(self, points: Any) -> np.ndarray:
        """Model-image pixels → original-image pixels (float64, same shape)."""
        sx, sy = self.scale_xy
        return self._apply(points, 1.0 / sx, 1.0 / sy)


@dataclasses.dataclass(frozen=True)
class ImageProcessorConfig:
    """The fields of a Qwen2-VL `preprocessor_config.json` that change pixel values.

    Defaults are transformers' class defaults (NOT the hub's: the hub file says max_pixels 12845056),
    so a file that omits a field behaves as transformers would.
    """

    min_pixels: int = 56 * 56
    max_pixels: int = 28 * 28 * 1280
    patch_size: int = 14
    temporal_patch_size: int = 2
    merge_size: int = 2
    image_mean: tuple[float, float, float] = CLIP_MEAN
    image_std: tuple[float, float, float] = CLIP_STD
    rescale_factor: float = 1 / 255
    resample: int = int(Image.Resampling.BICUBIC)
    do_resize: bool = True
    do_rescale: bool = True
    do_normalize: bool = True
    do_convert_rgb: bool = True

    def __post_init__(self):
        for name in ("min_pixels", "max_pixels", "patch_size", "temporal_patch_size", "merge_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"image processor field {name!r} must be a positive int, got {value!r}")
        if self.min_pixels > self.max_pixels:
            raise ValueError(f"min_pixels ({self.min_pixels}) must not exceed max_pixels ({self.max_pixels})")
        for name in ("image_mean", "image_std"):
            if len(getattr(self, name)) != 3:
                raise ValueError(
                    f"image processor field {name!r} must have 3 entries, got {getattr(self, name)!r}"
                )

    @property
    def factor(self) -> int:
        return self.patch_size * self.merge_size

    @property
    def patch_dim(self) -> int:
        return 3 * self.temporal_patch_size * self.patch_size**2

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "<dict>") -> ImageProcessorConfig:
        """Reads both key forms: `min_pixels`/`max_pixels` (hub files) and `size.shortest_edge/longest_edge`
        (what transformers 5 writes; both are pixel counts). As in transformers, min/max_pixels win.

        Args:
          d: the parsed JSON object.
          source: file name for error messages.
        """
        size = d.get("size") or {}
        if not isinstance(size, Mapping):
            raise ValueError(f"{source}: 'size' must be an object, got {size!r}")
        kw: dict[str, Any] = {}
        lo = d.get("min_pixels", size.get("shortest_edge", size.get("min_pixels")))
        hi = d.get("max_pixels", size.get("longest_edge", size.get("max_pixels")))
        if lo is not None:
            kw["min_pixels"] = lo
        if hi is not None:
            kw["max_pixels"] = hi
        for f in dataclasses.fields(cls):
            if f.name in d and f.name not in ("min_pixels", "max_pixels"):
                kw[f.name] = tuple(d[f.name]) if f.name in ("image_mean", "image_std") else d[f.name]
        try:
            return cls(**kw)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source}: {e}") from e

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike) -> ImageProcessorConfig:
        """Reads `<path>/preprocessor_config.json` (or the file itself if `path` is a file)."""
        file = os.fspath(path)
        if os.path.isdir(file):
            file = os.path.join(file, PREPROCESSOR_FILE)
        if not os.path.isfile(file):
            raise FileNotFoundError(f"image processor config not found: {file}")
        with open(file) as f:
            return cls.from_dict(json.load(f), source=file)


class ProcessedImage(NamedTuple):
    """One preprocessed image."""

    pixel_values: np.ndarray  # (P, C·T·p·p) float32
    grid_thw: np.ndarray  # (1, 3) int64, in patch units
    coords: CoordinateMap

    def num_tokens(self, merge_size: int = 2) -> int:
        """LLM tokens after the merge: t·h·w / merge²."""
        return int(self.grid_thw.prod()) // merge_size**2


def to_rgb_array(image: ImageLike) -> np.ndarray:
    """An image as (H, W, 3) uint8, compositing alpha onto white the way transformers does.

    Args:
      image: a PIL image, or a uint8 array (H, W), (H, W, 1), (H, W, 3) or (H, W, 4).
    """
    if isinstance(image, Image.Image):
        if "A" in image.getbands() or image.info.get("transparency") is not None:
            rgba = image.convert("RGBA")
            white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
            return np.array(Image.alpha_composite(white, rgba).convert("RGB"))
        return np.array(image.convert("RGB"))
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise ValueError(f"image arrays must be uint8 (H, W, C), got dtype {arr.dtype}")
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[-1] not in (1, 3, 4):
        raise ValueError(
            f"image arrays must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got shape {arr.shape}"
        )
    if arr.shape[-1] == 1:
        return np.repeat(arr, 3, axis=-1)
    if arr.shape[-1] == 4:
        alpha = arr[..., 3:4] / 255
        return np.round(alpha * arr[..., :3] + (1 - alpha) * 255).astype(np.uint8)
    return arr


class ImageProcessor:
    """Numpy/PIL twin of transformers' Qwen2-VL image processor (PIL backend)."""

    def __init__(self, config: ImageProcessorConfig | None = None):
        self.config = config or ImageProcessorConfig()

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, **overrides: Any) -> ImageProcessor:
        """Builds the processor from an HF directory's preprocessor_config.json.

        Args:
          path: model directory (or the JSON file itself).
          **overrides: ImageProcessorConfig fields that replace the file's, e.g. max_pixels=1258291 (the
            public NaviMaster training cap); None values are ignored.
        """
        config = ImageProcessorConfig.from_pretrained(path)
        overrides = {k: v for k, v in overrides.items() if v is not None}
        return cls(dataclasses.replace(config, **overrides) if overrides else config)

    def model_size(self, height: int, width: int) -> tuple[int, int]:
        """The (height, width) the model sees for an original image of this size."""
        c = self.config
        if not c.do_resize:
            return height, width
        return smart_resize(height, width, c.factor, c.min_pixels, c.max_pixels)

    def coordinate_map(self, height: int, width: int) -> CoordinateMap:
        """The original ↔ model-frame map of an image of this size (no pixels processed): the one place
        a map is made, for prompts (history in the model frame) and answers (back to the original)."""
        return CoordinateMap((height, width), self.model_size(height, width))

    def num_tokens(self, height: int, width: int) -> int:
        """LLM image tokens for an original image of this size, without processing it."""
        mh, mw = self.model_size(height, width)
        return (mh // self.config.patch_size) * (mw // self.config.patch_size) // self.config.merge_size**2

    def preprocess(self, image: ImageLike) -> ProcessedImage:
        """Resizes, normalises and patchifies one image.

        Args:
          image: PIL image or uint8 (H, W[, C]) array.

        Returns:
          ProcessedImage with pixel_values (P, 1176) float32 and grid_thw [[1, gh, gw]].
        """
        c = self.config
        rgb = to_rgb_array(image) if c.do_convert_rgb else np.asarray(image)
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ValueError(f"image must be (H, W, 3) after RGB conversion, got shape {rgb.shape}")
        cmap = self.coordinate_map(*rgb.shape[:2])
        (h, w), (mh, mw) = cmap.original_size, cmap.model_size
        if mh % c.factor or mw % c.factor:
            raise ValueError(f"image size {(h, w)} is not a multiple of {c.factor} and do_resize is false")
        if (mh, mw) != (h, w):
            rgb = np.array(Image.fromarray(rgb).resize((mw, mh), resample=c.resample))  # (H', W', 3) uint8
        x = rgb.astype(np.float64) * c.rescale_factor if c.do_rescale else rgb
        x = np.asarray(x, dtype=np.float32)
        if c.do_normalize:
            x = (x - np.array(c.image_mean, np.float32)) / np.array(c.image_std, np.float32)
        x = np.ascontiguousarray(x.transpose(2, 0, 1))  # (C, H', W')
        pixel_values, gh, gw = patchify(x, c.patch_size, c.merge_size, c.temporal_patch_size)
        grid = np.array([[1, gh, gw]], dtype=np.int64)
        return ProcessedImage(pixel_values, grid, cmap)

    def __call__(self, images: Sequence[ImageLike]) -> tuple[np.ndarray, np.ndarray, list[CoordinateMap]]:
        """Preprocesses several images and concatenates them.

        Returns:
          pixel_values (ΣP, 1176) float32, grid_thw (n, 3) int64, and one CoordinateMap per image.
        """
        done = [self.preprocess(im) for im in images]
        return concat_images(done, self.config.patch_dim)


def concat_images(
    images: Sequence[ProcessedImage], patch_dim: int = 1176
) -> tuple[np.ndarray, np.ndarray, list[CoordinateMap]]:
    """Concatenates processed images in order; an empty list gives (0, patch_dim) and (0, 3)."""
    if not images:
        return np.zeros((0, patch_dim), np.float32), np.zeros((0, 3), np.int64), []
    pv = np.concatenate([im.pixel_values for im in images], axis=0)
    grid = np.concatenate([im.grid_thw for im in images], axis=0)
    return pv, grid, [im.coords for im in images]


def patchify(image: np.ndarray, patch_size: int, merge_size: int, temporal_patch_size: int):
    """(C, H, W) float32 → ((H/p)·(W/p), C·T·p·p) rows in merge-block order, plus (gh, gw).

    The image is repeated along a new temporal axis of size T (a still image is a 2-frame clip).
    """
    _, height, width = image.shape
    gh, gw = height // patch_size, width // patch_size
    # Rows: 2×2 merge blocks in raster order, the m×m patches inside each; columns: channel, time, patch pixels.
    x = rearrange(
        image,
        "c (bh mh p) (bw mw q) -> bh bw mh mw c p q",
        mh=merge_size,
        mw=merge_size,
        p=patch_size,
        q=patch_size,
    )
    x = np.broadcast_to(x[:, :, :, :, :, None], (*x.shape[:5], temporal_patch_size, patch_size, patch_size))
    return rearrange(x, "bh bw mh mw c t p q -> (bh bw mh mw) (c t p q)"), gh, gw
