"""Settings of the OpenAI-compatible thought client (`config.thoughts.openai` of configs/collect.py).

Kept apart from `data/thought_client.py` so that validating a collection config never imports the `openai`
package; the client module re-exports `OpenAIChatConfig`.
"""

from __future__ import annotations

import dataclasses
import re
import urllib.parse

__all__ = ["OpenAIChatConfig"]

_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@dataclasses.dataclass(frozen=True, kw_only=True)
class OpenAIChatConfig:
    """Settings of `OpenAIChatThoughtGenerator`.

    Attributes:
      base_url: API root ("https://api.openai.com/v1", a vLLM server "http://127.0.0.1:8000/v1"); requests
        go to `{base_url}/chat/completions`.
      model: model name (GPT-4o in the paper).
      api_key_env: the NAME of the environment variable that holds the key, read at each request (the key
        never enters the config, caches, logs or errors); None sends no Authorization header.
      cache_dir: response cache directory (one JSON file per request hash).
      max_concurrency: most requests in flight at once.
      timeout_s: timeout of each network operation (connect, read, write) of one attempt.
      max_retries: retries after the first attempt (the SDK's policy: 408, 409, 429, 5xx, timeouts and
        connection errors; waits 0.5·2^k s, at most 8 s, less up to 25% jitter, or the server's
        Retry-After when it is at most 120 s).
      max_tokens, temperature: sampling parameters (part of the request hash).
    """

    base_url: str = "https://api.openai.com/v1"
    model: str = "gpt-4o"
    api_key_env: str | None = "OPENAI_API_KEY"
    cache_dir: str = "runs/thought_cache"
    max_concurrency: int = 4
    timeout_s: float = 60.0
    max_retries: int = 5
    max_tokens: int = 200
    temperature: float = 0.0

    def __post_init__(self) -> None:
        u = urllib.parse.urlsplit(self.base_url)
        if u.scheme not in ("http", "https") or not u.netloc:
            raise ValueError(f"OpenAIChatConfig.base_url must be an http(s) URL, got {self.base_url!r}")
        if self.api_key_env is not None and not _ENV_NAME.fullmatch(self.api_key_env):
            # never echo the value: a pasted key is the likely mistake
            raise ValueError(
                "OpenAIChatConfig.api_key_env must be the NAME of an environment variable (letters, digits, _), not a key"
            )
        for name, ok in (
            ("max_concurrency", self.max_concurrency >= 1),
            ("timeout_s", self.timeout_s > 0),
            ("max_retries", isinstance(self.max_retries, int) and self.max_retries >= 0),
            ("max_tokens", self.max_tokens >= 1),
            ("temperature", 0.0 <= self.temperature <= 2.0),
            ("cache_dir", bool(self.cache_dir)),
        ):
            if not ok:
                raise ValueError(f"OpenAIChatConfig.{name} is out of range: {getattr(self, name)!r}")
