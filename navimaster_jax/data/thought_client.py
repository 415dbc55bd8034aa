"""Thoughts from an OpenAI-compatible chat-completions server (GPT-4o in the paper), on the `openai` package.

`OpenAIChatThoughtGenerator` sends each step's appendix-A prompt (`thoughts.build_request`) with its
annotated images as base64 PNG data URLs. The `openai.OpenAI` client does the HTTP: base_url, timeouts,
and retries with exponential backoff on 408/409/429/5xx, timeouts and connection errors, honouring a
server's Retry-After (seconds or an HTTP date, up to 120 s; a longer one is not retried). This module adds
what the SDK does not:

* key hygiene: `api_key_env` names an environment variable that is read at each request and passed as that
  request's Authorization header; the key never enters the client object, the config, the cache, the
  progress file, logs or error messages (server text in errors is scrubbed of it);
* a request-hash disk cache, so a rerun over the same data makes no new calls, and a progress file of
  finished trajectories for resumable runs (`read_progress`);
* bounded concurrency: at most `max_concurrency` requests in flight, also across threads.

Loopback servers (a local vLLM) are reached directly, never through an environment proxy; redirects are
not followed, so the key only goes to `base_url`'s host.
"""

from __future__ import annotations

import base64
import collections
import concurrent.futures
import hashlib
import io
import json
import logging
import os
import tempfile
import threading
import urllib.parse
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import openai
from PIL import Image

from navimaster_jax.data.thought_config import OpenAIChatConfig
from navimaster_jax.data.thoughts import (
    FinalFrameFn,
    ThoughtGenerator,
    ThoughtRequest,
    clean_thought,
    step_request,
    with_thoughts,
)
from navimaster_jax.data.trajectory import Trajectory

logger = logging.getLogger(__name__)
_LOOPBACK = {"127.0.0.1", "localhost", "::1"}
# The SDK insists on a credential at construction; the real one (or none) goes in each request's headers.
_NOT_A_KEY = "unused-the-key-is-sent-per-request"


class ThoughtGenerationError(RuntimeError):
    """A thought could not be generated (HTTP error, retries exhausted, malformed reply, missing key)."""


def png_data_url(image: np.ndarray) -> str:
    """A uint8 (H, W, 3) image as a base64 PNG data URL (deterministic bytes for equal pixels)."""
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def request_hash(body: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of the request body (model, messages, sampling; never the key)."""
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def read_progress(path: str) -> set[tuple[str, str]]:
    """(source, episode_id) of the trajectories a previous `iter_annotate` run finished (a torn last line from
    a crash is ignored; a missing file means nothing was done)."""
    done: set[tuple[str, str]] = set()
    if not os.path.exists(path):
        return done
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                d = json.loads(line)
                done.add((d["source"], d["episode_id"]))
            except (ValueError, KeyError, TypeError):
                continue
    return done


class OpenAIChatThoughtGenerator(ThoughtGenerator):
    """Thoughts from an OpenAI-compatible chat-completions endpoint (see the module docstring).

    Each step's prompt and annotated images form one request; its sha256 keys an on-disk cache, so a
    rerun over the same data makes no new calls. `iter_annotate` runs the steps of a window of trajectories
    concurrently (at most `max_concurrency` requests in flight, also when `generate` is called from several
    threads) and appends finished (source, episode_id) to `progress_path`. `stats` counts http_calls (every
    attempt sent), retries, cache_hits and generated.

    Args:
      config: the OpenAIChatConfig.
      final_frame_fn: the GUI screenshot after a trajectory's last action, or None (see `data/thoughts.py`).
    """

    def __init__(self, config: OpenAIChatConfig, final_frame_fn: FinalFrameFn | None = None):
        self.config = config
        self.final_frame_fn = final_frame_fn
        self._slots = threading.BoundedSemaphore(config.max_concurrency)
        self._lock = threading.Lock()
        self._calls = threading.local()  # the SDK reports a call's attempts in the thread that made it
        self.stats = {"http_calls": 0, "retries": 0, "cache_hits": 0, "generated": 0}
        os.makedirs(config.cache_dir, exist_ok=True)
        host = urllib.parse.urlsplit(config.base_url).hostname or ""
        self._client = openai.OpenAI(
            base_url=config.base_url,
            api_key=_NOT_A_KEY,
            max_retries=config.max_retries,
            timeout=config.timeout_s,
            on_retry=self._on_retry,
            on_call_finished=self._on_call_finished,
            # trust_env=False: no environment proxy for a loopback server
            http_client=openai.DefaultHttpxClient(trust_env=host not in _LOOPBACK, follow_redirects=False),
        )

    def __repr__(self) -> str:
        c = self.config
        return f"OpenAIChatThoughtGenerator(base_url={c.base_url!r}, model={c.model!r}, api_key_env={c.api_key_env!r})"

    def close(self) -> None:
        """Closes the HTTP connection pool (the generator still answers from its cache afterwards)."""
        self._client.close()

    def request_body(self, request: ThoughtRequest) -> dict[str, Any]:
        """The chat-completions JSON body of a request (text first, then the images in order)."""
        content: list[dict[str, Any]] = [{"type": "text", "text": request.text}]
        content += [{"type": "image_url", "image_url": {"url": png_data_url(im)}} for im in request.images]
        c = self.config
        return {
            "model": c.model,
            "messages": [{"role": "user", "content": content}],
            "max_tokens": c.max_tokens,
            "temperature": c.temperature,
        }

    def generate(self, trajectory: Trajectory, step_index: int) -> str:
        return self.complete(step_request(trajectory, step_index, self.final_frame_fn))

    def complete(self, request: ThoughtRequest) -> str:
        """The thought of one request: from the cache, else from the endpoint (then cached).

        Raises:
          ThoughtGenerationError: on a non-retryable HTTP error, exhausted retries, a malformed reply or a
            missing key.
        """
        body = self.request_body(request)
        h = request_hash(body)
        path = os.path.join(self.config.cache_dir, h[:2], h + ".json")
        if os.path.exists(path):
            with open(path, encoding="utf-8") as f:
                thought = json.load(f)["thought"]
            with self._lock:
                self.stats["cache_hits"] += 1
            return thought
        with self._slots:
            thought = self._post(body)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(
                {"request_hash": h, "model": self.config.model, "key": list(request.key), "thought": thought},
                f,
            )
        os.replace(tmp, path)  # atomic: a crash leaves no half-written entry
        with self._lock:
            self.stats["generated"] += 1
        return thought

    def iter_annotate(
        self, trajectories: Iterable[Trajectory], progress_path: str | None = None, window: int = 8
    ) -> Iterator[Trajectory]:
        """Yields trajectories with thoughts, in input order, keeping up to `window` trajectories in flight."""
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=self.config.max_concurrency)
        pending: collections.deque = collections.deque()
        try:
            for traj in trajectories:
                pending.append((traj, [pool.submit(self.generate, traj, i) for i in range(len(traj.steps))]))
                while len(pending) > window:
                    yield self._finish(*pending.popleft(), progress_path)
            while pending:
                yield self._finish(*pending.popleft(), progress_path)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def _finish(self, traj: Trajectory, futures: list, progress_path: str | None) -> Trajectory:
        out = with_thoughts(traj, [f.result() for f in futures])
        if progress_path is not None:
            with self._lock, open(progress_path, "a", encoding="utf-8") as f:
                f.write(
                    json.dumps(
                        {"source": traj.source, "episode_id": traj.episode_id, "steps": len(traj.steps)}
                    )
                    + "\n"
                )
        return out

    # ---- HTTP, through the SDK -----------------------------------------------------------------------------

    def _api_key(self) -> str | None:
        name = self.config.api_key_env
        if name is None:
            return None
        key = os.environ.get(name)
        if not key:
            raise ThoughtGenerationError(
                f"environment variable {name} (OpenAIChatConfig.api_key_env) is not set"
            )
        return key

    def _on_retry(self, event: openai.RetryEvent) -> None:
        why = {"http": f"HTTP {event.status_code}", "timeout": f"timed out after {self.config.timeout_s}s"}
        logger.warning(
            "chat completion %s (attempt %d of %d); retrying in %.2fs",
            why.get(event.reason, "connection error"),
            event.attempt,
            event.max_attempts,
            event.planned_delay,
        )
        with self._lock:
            self.stats["retries"] += 1

    def _on_call_finished(self, event: openai.CallFinishedEvent) -> None:
        self._calls.attempts = event.attempts_sent
        with self._lock:
            self.stats["http_calls"] += event.attempts_sent

    def _post(self, body: dict[str, Any]) -> str:
        c = self.config
        url = c.base_url.rstrip("/") + "/chat/completions"
        key = self._api_key()
        # Omit() drops the SDK's own Authorization header: api_key_env=None sends none
        auth = {"Authorization": f"Bearer {key}" if key else openai.Omit()}
        self._calls.attempts = 0
        try:
            raw = self._client.chat.completions.with_raw_response.create(**body, extra_headers=auth)
            payload = raw.http_response.content
        except openai.OpenAIError as e:
            attempts = self._calls.attempts or 1
            failed = f"failed after {attempts} attempts" if attempts > 1 else "failed"
            raise ThoughtGenerationError(
                f"chat completion at {url} {failed}: {_describe(e, c, key)}"
            ) from None
        return _parse_reply(payload, url, key)


def _describe(e: openai.OpenAIError, config: OpenAIChatConfig, key: str | None) -> str:
    """What went wrong, with any server text scrubbed of the key."""
    if isinstance(e, openai.APIStatusError):
        return f"HTTP {e.status_code}: {_error_body(e, key)}"
    if isinstance(e, openai.APITimeoutError):
        return f"timed out after {config.timeout_s}s"
    if isinstance(e, openai.APIConnectionError):
        return f"connection error: {_scrub(str(e.__cause__ or e), key)}"
    return f"{type(e).__name__}: {_scrub(str(e), key)}"


def _scrub(text: str, key: str | None) -> str:
    """Removes the key from text a server sent back (a misbehaving one may echo the request headers)."""
    return text.replace(key, "***") if key else text


def _error_body(e: openai.APIStatusError, key: str | None) -> str:
    try:
        raw = e.response.content[:2000]
    except Exception:  # the body is diagnostics only
        raw = b""
    return _scrub(" ".join(raw.decode("utf-8", "replace").split())[:300], key)


def _parse_reply(payload: bytes, url: str, key: str | None) -> str:
    # Parsed here, not by the SDK's models: a server that answers 200 with a non-JSON body, or with
    # content parts instead of a string (some OpenAI-compatible servers), gets a clear error or is joined.
    try:
        d = json.loads(payload)
        content = d["choices"][0]["message"]["content"]
        if isinstance(content, list):
            content = " ".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str):
            raise TypeError("content is not a string")
    except (ValueError, KeyError, IndexError, TypeError) as e:
        snippet = _scrub(payload[:200].decode("utf-8", "replace"), key)
        raise ThoughtGenerationError(f"chat completion at {url}: malformed reply ({e}): {snippet}") from None
    thought = clean_thought(content)
    if not thought:
        raise ThoughtGenerationError(f"chat completion at {url}: empty thought")
    return thought
