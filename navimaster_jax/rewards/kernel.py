"""NaviMaster's distance-aware reward (paper §3.3, appendices E and H) as a jitted, vmapped kernel.

R(i, j) = λ1·R_F + λ2·R_T + λ3·R_G with
  R_F = format_ok,  R_T = [pred_type = gt_type],
  R_G = shaping(d)·[p < θh]  (paper eq. 7 for the dense variant: (1 − d/θd)·[d < θd, p < θh]).

The reward is one pure per-example function `(pred, gt, params) -> (reward, components)` lifted with
`jax.vmap` over rollouts G and then prompts B. The variant (dense / sparse / stepped / relative here; the
box-aware gaussian / quadratic / chebyshev / hit of the GUI-grounding literature in `variants.py`) is
static; every number (θd, θh, λ, radii, σ) is a traced array, so changing θd never recompiles and θd can be
vmapped (`compute_rewards_multi_threshold`).

Departures from the public code (official_code.md §2.5), on purpose:
  * R_T is binary, as in the paper; the public code's 0.5 partial type credit for a wrong input_text is
    not reproduced.
  * look_down earns grounding 1 when the type matches (the public code gives it 0, an omission).
  * The depth gate applies to every variant; `theta_h=None` turns it off (the public code has none).
  * A predicted point must lie in [0, W) × [0, H) to earn grounding (the public code does not check).

Type and grounding use only what the encoder parsed: a response that fails to parse has pred_type −1, so it
scores 0 on every component (the public code can still give it type credit).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navimaster_jax.actions.space import POINT_ACTIONS, ActionType
from navimaster_jax.schema import is_finite_number

#: Incremented each time a kernel body is traced; tests assert it stays put on repeated calls.
TRACE_COUNTS: collections.Counter[str] = collections.Counter()

_POINT_TYPES = tuple(sorted(POINT_ACTIONS))  # click, long_press, moveto
# Types whose argument is the type itself: grounding is 1 on a type match.
_ARGLESS_TYPES = (
    ActionType.NAVIGATE_HOME,
    ActionType.NAVIGATE_BACK,
    ActionType.WAIT,
    ActionType.TURN_LEFT,
    ActionType.TURN_RIGHT,
    ActionType.TURN_AROUND,
    ActionType.LOOK_DOWN,
    ActionType.STOP,
)


class RewardInputs(NamedTuple):
    """Fixed-shape arrays the reward kernel consumes: B prompts (ground truth) × G rollouts (predictions).

    Everything is numpy on the host, built by `inputs.encode_batch` (defined here, as the kernel's input
    contract, so the kernel needs no parser); padding slots have `valid=False` / `prompt_valid=False` and
    score 0. Depth values are read on the host from the step's depth map at the predicted and true points (0
    for GUI screenshots, whose depth map is all zero, and for points outside the image), so the kernel never
    indexes a variable-size image.
    """

    # predictions, (B, G)
    valid: np.ndarray  # bool: a real rollout (not padding)
    format_ok: np.ndarray  # bool: ParseStatus.OK
    pred_type: np.ndarray  # int32 ActionType, -1 when unparsed
    pred_point: np.ndarray  # float32 (B, G, 2): point / start point, 0 when absent
    pred_end: np.ndarray  # float32 (B, G, 2): scroll end point, 0 when absent
    pred_has_point: np.ndarray  # bool
    pred_has_end: np.ndarray  # bool
    pred_direction: np.ndarray  # int32 Direction (given, or derived from start/end)
    pred_text_match: np.ndarray  # bool: input_text token-F1 > 0.5 / open_app name match vs ground truth
    pred_depth: np.ndarray  # float32: depth at pred_point (metres)
    pred_end_depth: np.ndarray  # float32: depth at pred_end
    # ground truth, (B,)
    prompt_valid: np.ndarray  # bool
    gt_type: np.ndarray  # int32 ActionType
    gt_point: np.ndarray  # float32 (B, 2)
    gt_end: np.ndarray  # float32 (B, 2)
    gt_has_point: np.ndarray  # bool
    gt_has_end: np.ndarray  # bool
    gt_direction: np.ndarray  # int32 Direction
    gt_depth: np.ndarray  # float32
    gt_end_depth: np.ndarray  # float32
    gt_box: np.ndarray  # float32 (B, 4): the target element's (x0, y0, x1, y1), same pixels; 0 when absent
    gt_has_box: np.ndarray  # bool: the step has a target box (only the box-aware variants read it)
    image_size: np.ndarray  # float32 (B, 2): (width, height) of the frame the coordinates live in
    domain: np.ndarray  # int32 Domain


class RewardParams(NamedTuple):
    """Traced numbers of the reward, all float32 scalars (or a leading axis when vmapped)."""

    theta_d: jax.Array  # θd, pixels
    theta_h: jax.Array  # θh, metres; +inf when the depth gate is off
    lambdas: jax.Array  # (3,): λ1 format, λ2 type, λ3 grounding
    sparse_radius: jax.Array  # θ̂d of the sparse ablation, pixels
    relative_threshold: jax.Array  # threshold on 0–1000 normalised coordinates
    gaussian_alpha: jax.Array  # α of the gaussian variant: σ = α·(box width, height)
    gaussian_fallback_sigma: jax.Array  # the gaussian variant's σ in pixels for a step without a box


# ---------------------------------------------------------------------------------------------------
# Variants: how a predicted point earns R_G. The registered variants live in `variants.py`.


def pixel_distance(a: jax.Array, b: jax.Array, size: jax.Array) -> jax.Array:
    """‖a − b‖₂ in pixels (`size` unused: the signature of GroundingVariant.distance)."""
    del size
    return jnp.sqrt(jnp.sum(jnp.square(a - b)))


class GroundingVariant(NamedTuple):
    """How one predicted point earns R_G (before the in-image rule and the depth gate, which every variant
    shares).

    Attributes:
      distance, shaping: R_G = shaping(distance(p, g, size), params), g the ground-truth point (the
        NaviMaster variants); a scroll's worse endpoint decides: shaping(max(d_start, d_end)).
      threshold_field: the RewardParams (and RewardConfig) field a threshold sweep varies.
      score: if set, replaces distance and shaping: score(p, g, box, boxed, size, params) ≥ 0 sees the
        step's target box (x0, y0, x1, y1); `boxed` is False where the step has none of positive area, and
        the variant's stated fallback applies. A scroll scores both endpoints with boxed False (the box is
        the scrolled container, not an endpoint's target) and takes the smaller score.
      max_grounding: the largest R_G (2 where the source adds 1 inside the box); RewardConfig.max_reward
        uses it.
    """

    distance: Callable[[jax.Array, jax.Array, jax.Array], jax.Array] | None
    shaping: Callable[[jax.Array, RewardParams], jax.Array] | None
    threshold_field: str
    score: Callable[..., jax.Array] | None = None
    max_grounding: float = 1.0


#: Variant name → GroundingVariant, filled by `rewards/variants.py` (which the package imports): the
#: NaviMaster distance variants and the box-aware ones of the GUI-grounding literature.
VARIANTS: dict[str, GroundingVariant] = {}
#: Variants scored on the response text rather than by this kernel, name → their RewardConfig check:
#: `release` (rewards/release.py, the public code's reward; `rewards.score_rollouts` dispatches).
TEXT_VARIANTS: dict[str, Callable[[RewardConfig], None]] = {}


# ---------------------------------------------------------------------------------------------------
# Config.


def _check_positive(name: str, value: float) -> None:
    if not (is_finite_number(value) and value > 0):
        raise ValueError(f"RewardConfig.{name} must be a finite number > 0, got {value!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class RewardConfig:
    """The reward block of the config.

    Attributes:
      variant: grounding shaping, one of VARIANTS (`variants.py`): dense (paper), sparse (hard-reward
        ablation), stepped (the public code), relative (appendix H); the box-aware gaussian (GUI-G²),
        quadratic (SE-GUI), chebyshev (UI-AGILE) and hit (GTA1); or release (`release.py`: the public code's
        reward on the response text; θh None, θd 200 and λ (0.1, 1, 1) are required).
      theta_d: θd, the distance threshold in pixels of the original frame (200, defined on ≥1280×720).
      theta_h: θh, the depth-disparity threshold in metres (1.0); None switches the depth gate off. It must
        be > 0: θh = 0 would make [p < θh] false everywhere, GUI included, i.e. no grounding reward at
        all, which is never what a config means.
      lambdas: (λ1, λ2, λ3) weights of format, type and grounding, each finite and ≥ 0.
      sparse_radius: θ̂d of the sparse variant in pixels (20); also the hit variant's radius on steps
        without a box.
      relative_threshold: the relative variant's threshold on 0–1000 normalised coordinates (140).
      gaussian_alpha: α of the gaussian variant, σ = α·(box width, height) (0.5, GUI-G²'s code).
      gaussian_fallback_sigma: the gaussian variant's σ in pixels on steps without a box; None =
        θd/(2√(2 ln 2)) ≈ 0.425·θd, the σ whose full width at half maximum is θd: R = 1/2 at d = θd/2,
        where the dense reward is 1/2 too, and 1/16 at d = θd.
    """

    variant: str = "dense"
    theta_d: float = 200.0
    theta_h: float | None = 1.0
    lambdas: tuple[float, float, float] = (0.1, 1.0, 1.0)
    sparse_radius: float = 20.0
    relative_threshold: float = 140.0
    gaussian_alpha: float = 0.5
    gaussian_fallback_sigma: float | None = None

    def __post_init__(self):
        if self.variant not in VARIANTS and self.variant not in TEXT_VARIANTS:
            known = sorted({*VARIANTS, *TEXT_VARIANTS})
            raise ValueError(f"RewardConfig.variant={self.variant!r} is unknown; known variants: {known}")
        _check_positive("theta_d", self.theta_d)
        _check_positive("sparse_radius", self.sparse_radius)
        _check_positive("relative_threshold", self.relative_threshold)
        _check_positive("gaussian_alpha", self.gaussian_alpha)
        if self.gaussian_fallback_sigma is not None:
            _check_positive("gaussian_fallback_sigma", self.gaussian_fallback_sigma)
        if self.theta_h is not None and not (is_finite_number(self.theta_h) and self.theta_h > 0):
            raise ValueError(
                f"RewardConfig.theta_h must be None (gate off) or a finite number > 0, got {self.theta_h!r}"
            )
        try:
            lambdas = tuple(self.lambdas)
        except TypeError:
            lambdas = ()
        if len(lambdas) != 3:
            raise ValueError(f"RewardConfig.lambdas must have 3 entries (λ1, λ2, λ3), got {self.lambdas!r}")
        for i, lam in enumerate(lambdas):
            if not (is_finite_number(lam) and lam >= 0):
                raise ValueError(f"RewardConfig.lambdas[{i}] must be finite and ≥ 0, got {lam!r}")
        object.__setattr__(self, "lambdas", tuple(float(x) for x in lambdas))
        TEXT_VARIANTS.get(self.variant, lambda config: None)(self)

    @property
    def max_reward(self) -> float:
        """λ1 + λ2 + λ3·max R_G (max R_G = 2 for quadratic and chebyshev, else 1): the largest total."""
        lam = self.lambdas
        spec = VARIANTS.get(self.variant)
        return float(lam[0] + lam[1] + lam[2] * (spec.max_grounding if spec else 1.0))

    def params(self) -> RewardParams:
        """The traced numbers as float32 arrays (θh = +inf when the gate is off); cached per config."""
        return _params_of(self)


@functools.lru_cache(maxsize=64)
def _params_of(config: RewardConfig) -> RewardParams:
    # Built once per (hashable, frozen) config: five host→device copies cost more than the kernel's math.
    f32 = np.float32
    sigma = config.gaussian_fallback_sigma
    sigma = config.theta_d / (2.0 * np.sqrt(2.0 * np.log(2.0))) if sigma is None else sigma
    return RewardParams(
        theta_d=jnp.asarray(config.theta_d, f32),
        theta_h=jnp.asarray(np.inf if config.theta_h is None else config.theta_h, f32),
        lambdas=jnp.asarray(config.lambdas, f32),
        sparse_radius=jnp.asarray(config.sparse_radius, f32),
        relative_threshold=jnp.asarray(config.relative_threshold, f32),
        gaussian_alpha=jnp.asarray(config.gaussian_alpha, f32),
        gaussian_fallback_sigma=jnp.asarray(sigma, f32),
    )


# ---------------------------------------------------------------------------------------------------
# The per-example reward.

# RewardInputs lists the (B, G) prediction fields first, then the (B,) ground truth from prompt_valid on.
_PRED_FIELDS = RewardInputs._fields[: RewardInputs._fields.index("prompt_valid")]
_GT_FIELDS = tuple(f for f in RewardInputs._fields if f not in _PRED_FIELDS)
_PAIR_FIELDS = frozenset({"pred_point", "pred_end", "gt_point", "gt_end", "image_size"})
_INT_FIELDS = frozenset({"pred_type", "pred_direction", "gt_type", "gt_direction", "domain"})
_FLOAT_FIELDS = (
    frozenset({"pred_depth", "pred_end_depth", "gt_depth", "gt_end_depth", "gt_box"}) | _PAIR_FIELDS
)


def _any_of(value: jax.Array, options: tuple[int, ...]) -> jax.Array:
    return jnp.any(jnp.stack([value == int(o) for o in options]))


def reward_one(
    pred: dict[str, jax.Array], gt: dict[str, jax.Array], params: RewardParams, *, variant: str
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The reward of one response against its ground truth.

    Args:
      pred: the prediction fields of RewardInputs for one (prompt, rollout), scalars and (2,) points.
      gt: the ground-truth fields of RewardInputs for one prompt.
      params: RewardParams (scalars).
      variant: a key of VARIANTS (static).

    Returns:
      (R, components): R = λ1·R_F + λ2·R_T + λ3·R_G, and float32 scalars format, type, grounding,
      distance (pixels; max over the two endpoints for a scroll), depth_gap (metres, p), in_image,
      depth_ok, distance_ok, depth_gate_blocked and measured. All but the first three are 0 unless
      `measured`: the types match and both sides carry the point(s) the grounding compares. distance_ok
      marks a point on the image whose distance alone would earn grounding (the variant's score > 0);
      depth_gate_blocked marks such a point whose depth gap fails the gate: the credit θh takes away.
    """
    spec = VARIANTS[variant]
    size = gt["image_size"]  # (2,): (W, H)
    live = pred["valid"] & gt["prompt_valid"]
    type_ok = live & (pred["pred_type"] == gt["gt_type"])
    gt_type = gt["gt_type"]

    def inside(p: jax.Array) -> jax.Array:
        # [0, W) × [0, H): a point on the far edge is already off the image.
        return (p[0] >= 0) & (p[0] < size[0]) & (p[1] >= 0) & (p[1] < size[1])

    if spec.score is None:  # R_G = shaping(metric): a scroll is judged by its farther endpoint
        d_start = spec.distance(pred["pred_point"], gt["gt_point"], size)
        d_end = spec.distance(pred["pred_end"], gt["gt_end"], size)
        s_point = spec.shaping(d_start, params)
        s_scroll = spec.shaping(jnp.maximum(d_start, d_end), params)
    else:  # box-aware: a box of zero width or height is no box; scroll endpoints have no box of their own
        box = gt["gt_box"]  # (4,)
        boxed = gt["gt_has_box"] & (box[2] > box[0]) & (box[3] > box[1])
        s_point = spec.score(pred["pred_point"], gt["gt_point"], box, boxed, size, params)
        s_scroll = jnp.minimum(
            spec.score(pred["pred_point"], gt["gt_point"], box, False, size, params),
            spec.score(pred["pred_end"], gt["gt_end"], box, False, size, params),
        )
    gap_start = jnp.abs(pred["pred_depth"] - gt["gt_depth"])
    gap_end = jnp.abs(pred["pred_end_depth"] - gt["gt_end_depth"])
    in_start = pred["pred_has_point"] & inside(pred["pred_point"])
    in_end = pred["pred_has_end"] & inside(pred["pred_end"])

    # A single point: click / long_press / moveto, and input_text whose GT carries a point.
    point_ok = in_start & (gap_start < params.theta_h)
    point_g = jnp.where(point_ok, s_point, 0.0)
    # Scroll by start/end: both endpoints on the image and through the gate; the worse one decides.
    scroll_pts = gt["gt_has_point"] & gt["gt_has_end"] & pred["pred_has_point"] & pred["pred_has_end"]
    scroll_ok = in_start & in_end & (gap_start < params.theta_h) & (gap_end < params.theta_h)
    scroll_g = jnp.where(
        scroll_pts,
        jnp.where(scroll_ok, s_scroll, 0.0),
        ((pred["pred_direction"] == gt["gt_direction"]) & (gt["gt_direction"] != 0)).astype(jnp.float32),
    )
    text = pred["pred_text_match"].astype(jnp.float32)
    input_g = text * jnp.where(gt["gt_has_point"], point_g, 1.0)

    is_point = _any_of(gt_type, _POINT_TYPES)
    is_input = gt_type == int(ActionType.INPUT_TEXT)
    is_scroll = gt_type == int(ActionType.SCROLL)
    grounding = jnp.select(
        [
            is_point,
            is_input,
            is_scroll,
            gt_type == int(ActionType.OPEN_APP),
            _any_of(gt_type, _ARGLESS_TYPES),
        ],
        [point_g, input_g, scroll_g, text, jnp.ones_like(text)],
        0.0,
    )
    grounding = jnp.where(type_ok, grounding, 0.0)

    r_format = (live & pred["format_ok"]).astype(jnp.float32)
    r_type = type_ok.astype(jnp.float32)
    lam = params.lambdas
    total = lam[0] * r_format + lam[1] * r_type + lam[2] * grounding

    # Diagnostics in pixels and metres whatever the variant's metric.
    one_point = (is_point | (is_input & gt["gt_has_point"])) & pred["pred_has_point"]
    two_points = is_scroll & scroll_pts
    measured = type_ok & (one_point | two_points)
    px_start = pixel_distance(pred["pred_point"], gt["gt_point"], size)
    px_end = pixel_distance(pred["pred_end"], gt["gt_end"], size)
    distance = jnp.where(two_points, jnp.maximum(px_start, px_end), px_start)
    depth_gap = jnp.where(two_points, jnp.maximum(gap_start, gap_end), gap_start)
    in_image = jnp.where(two_points, in_start & in_end, in_start)
    depth_ok = depth_gap < params.theta_h
    # The variant's own score decides "within the distance threshold" (θd, θ̂d, relative, or the box).
    near = jnp.where(two_points, s_scroll, s_point) > 0
    f32 = jnp.float32
    credited = measured & in_image & near  # what the distance alone would reward
    components = {
        "format": r_format,
        "type": r_type,
        "grounding": grounding,
        "distance": jnp.where(measured, distance, 0.0),
        "depth_gap": jnp.where(measured, depth_gap, 0.0),
        "in_image": (measured & in_image).astype(f32),
        "depth_ok": (measured & depth_ok).astype(f32),
        "distance_ok": credited.astype(f32),
        "depth_gate_blocked": (credited & ~depth_ok).astype(f32),
        "measured": measured.astype(f32),
    }
    return total, components


def _reward_grid(pred, gt, params, variant):
    # vmap over rollouts G (the ground truth is shared), then over prompts B.
    one = functools.partial(reward_one, variant=variant)
    over_g = jax.vmap(one, in_axes=(0, None, None))
    return jax.vmap(over_g, in_axes=(0, 0, None))(pred, gt, params)


@functools.partial(jax.jit, static_argnames=("variant",))
def _rewards_jit(pred, gt, params, variant):
    TRACE_COUNTS["compute_rewards"] += 1
    return _reward_grid(pred, gt, params, variant)


@functools.partial(jax.jit, static_argnames=("variant",))
def _rewards_multi_jit(pred, gt, params, thresholds, variant):
    TRACE_COUNTS["compute_rewards_multi_threshold"] += 1
    field = VARIANTS[variant].threshold_field

    def at(threshold):
        total, components = _reward_grid(pred, gt, params._replace(**{field: threshold}), variant)
        # Only these depend on the threshold; broadcasting the other components K times would cost more
        # memory traffic than the whole computation.
        return total, {"grounding": components["grounding"]}

    return jax.vmap(at)(thresholds)


# ---------------------------------------------------------------------------------------------------
# Host-side entry points.


def split_inputs(inputs: RewardInputs) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Checks shapes and dtypes of RewardInputs and splits them into prediction and ground-truth dicts.

    Args:
      inputs: RewardInputs with B prompts × G rollouts.

    Returns:
      (pred, gt) dicts of numpy arrays cast to bool / int32 / float32.

    Raises:
      ValueError: naming the field whose shape is wrong, or the prompt whose image size is not > 0 or whose
        box is not finite and ordered.
    """
    if not isinstance(inputs, RewardInputs):
        raise ValueError(f"compute_rewards expects RewardInputs, got {type(inputs).__name__}")
    valid = np.asarray(inputs.valid)
    if valid.ndim != 2 or 0 in valid.shape:
        raise ValueError(f"RewardInputs.valid must have shape (B, G) with B, G ≥ 1, got {valid.shape}")
    b, g = valid.shape
    pred, gt = {}, {}
    for name in RewardInputs._fields:
        lead = (b, g) if name in _PRED_FIELDS else (b,)
        want = (*lead, 2) if name in _PAIR_FIELDS else (*lead, 4) if name == "gt_box" else lead
        dtype = np.float32 if name in _FLOAT_FIELDS else np.int32 if name in _INT_FIELDS else np.bool_
        value = np.asarray(getattr(inputs, name), dtype=dtype)
        if value.shape != want:
            raise ValueError(
                f"RewardInputs.{name} must have shape {want} for B={b}, G={g}, got {value.shape}"
            )
        (pred if name in _PRED_FIELDS else gt)[name] = value
    size = gt["image_size"]
    bad = gt["prompt_valid"] & ~np.all(np.isfinite(size) & (size > 0), axis=-1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"RewardInputs.image_size[{i}] must be finite and > 0, got {size[i].tolist()}")
    box = gt["gt_box"]
    ordered = np.all(np.isfinite(box), axis=-1) & (box[:, 0] <= box[:, 2]) & (box[:, 1] <= box[:, 3])
    bad = gt["prompt_valid"] & gt["gt_has_box"] & ~ordered
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"RewardInputs.gt_box[{i}] must be finite with x0 ≤ x1, y0 ≤ y1, got {box[i].tolist()}"
        )
    return pred, gt


def compute_rewards(inputs: RewardInputs, config: RewardConfig) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Rewards of B prompts × G rollouts.

    Args:
      inputs: RewardInputs (host numpy arrays, from `encode_batch`).
      config: RewardConfig; its variant picks the compiled kernel, its numbers are traced.

    Returns:
      (total, components): total R (B, G) float32 and a dict of (B, G) float32 components (see
      `reward_one`); padding rows are 0 everywhere.
    """
    _kernel_variant(config)
    pred, gt = split_inputs(inputs)
    return _rewards_jit(pred, gt, config.params(), variant=config.variant)


def _kernel_variant(config: RewardConfig) -> None:
    if config.variant in TEXT_VARIANTS:
        raise ValueError(
            f"RewardConfig.variant={config.variant!r} scores the response text, not parsed inputs: call "
            "rewards.score_rollouts with the texts"
        )


def compute_rewards_multi_threshold(
    inputs: RewardInputs, config: RewardConfig, theta_ds: np.ndarray | jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Rewards for K thresholds at once (reward-vs-threshold curves), one compiled vmap over the threshold.

    The swept field is the variant's threshold (`GroundingVariant.threshold_field`): θd for dense, stepped,
    quadratic and chebyshev, θ̂d (sparse_radius) for sparse and hit, relative_threshold for relative,
    gaussian_fallback_sigma for gaussian (the box-aware variants' thresholds act only on steps without a box).

    Args:
      inputs: RewardInputs with B prompts × G rollouts.
      config: RewardConfig; every other number is taken from it.
      theta_ds: (K,) thresholds, each > 0.

    Returns:
      (total, {"grounding": R_G}), both (K, B, G). The other components do not depend on the threshold:
      take them from `compute_rewards`.
    """
    thresholds = np.asarray(theta_ds, dtype=np.float32)
    if thresholds.ndim != 1 or thresholds.size == 0 or not np.all(np.isfinite(thresholds) & (thresholds > 0)):
        raise ValueError(f"theta_ds must be a non-empty (K,) array of finite values > 0, got {theta_ds!r}")
    _kernel_variant(config)
    pred, gt = split_inputs(inputs)
    return _rewards_multi_jit(pred, gt, config.params(), thresholds, variant=config.variant)
