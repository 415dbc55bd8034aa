"""Text-argument matching for input_text and open_app (the public reward's rules, written once).

* `token_f1` is the F1 over the SETS of lower-cased whitespace tokens (NaviMaster's `agent.py`): duplicates
  count once, punctuation stays attached to its token, no substring rule. An empty token set on either side
  gives 0.0 (so two empty strings have F1 0.0; `text_matches` still accepts them as an exact match).
* `text_matches` = exact equality after `str.strip()`, or F1 strictly above 0.5 (the reward's `> 0.5`).
* `app_matches` = equality after `str.strip()` and `str.casefold()` (case-insensitive, Unicode-aware).
  The public reward compares app names case-sensitively; we deliberately forgive capitalisation
  ("maps" vs "Maps") since the app is the same, and keep every other difference significant.

Pure Python, no numpy: the batch encoder calls these once per text-bearing rollout.
"""

from __future__ import annotations

__all__ = ["app_matches", "text_matches", "token_f1"]


def _f1_of_sets(pred: set[str] | frozenset[str], gt: set[str] | frozenset[str]) -> float:
    if not pred or not gt:
        return 0.0
    common = len(pred & gt)
    if common == 0:
        return 0.0
    precision = common / len(pred)
    recall = common / len(gt)
    return 2.0 * precision * recall / (precision + recall)


def token_f1(pred: str, gt: str) -> float:
    """Set-of-tokens F1 between two strings.

    Args:
      pred: the predicted text.
      gt: the ground-truth text.

    Returns:
      F1 in [0, 1] over the sets of lower-cased whitespace-separated tokens; 0.0 when either set is empty.
    """
    return _f1_of_sets(set(pred.lower().split()), set(gt.lower().split()))


def text_matches(pred: str, gt: str) -> bool:
    """Whether a typed text counts as correct: exact match after stripping, or token F1 > 0.5.

    Args:
      pred: the predicted text.
      gt: the ground-truth text.

    Returns:
      True when `pred.strip() == gt.strip()` or `token_f1(pred, gt) > 0.5`.
    """
    return pred.strip() == gt.strip() or token_f1(pred, gt) > 0.5


def app_matches(pred: str, gt: str) -> bool:
    """Whether a predicted app name names the ground-truth app: case-insensitive, stripped equality.

    Args:
      pred: the predicted app name.
      gt: the ground-truth app name.

    Returns:
      True when the two names are equal after `strip()` and `casefold()`.
    """
    return pred.strip().casefold() == gt.strip().casefold()
