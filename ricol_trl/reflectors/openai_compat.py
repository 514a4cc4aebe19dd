"""A reflector that calls any OpenAI-compatible chat-completions endpoint (OpenAI, a vLLM server,
...) with the standard library only: ``urllib.request`` and a thread pool."""

from __future__ import annotations

import email.utils
import http.client
import json
import os
import random
import socket
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from .prompting import DEFAULT_MAX_FEEDBACK_CHARS, DEFAULT_TEMPLATE, PromptedReflector, PromptTemplate

__all__ = ["OpenAIReflector", "DEFAULT_BASE_URL"]

#: Used when neither ``base_url`` nor ``$OPENAI_BASE_URL`` is set.
DEFAULT_BASE_URL = "https://api.openai.com/v1"

_RETRY_STATUS = {408, 409, 425, 429}


class _Retryable(Exception):
    def __init__(self, message: str, retry_after: float | None = None):
        super().__init__(message)
        self.retry_after = retry_after


class _Fatal(Exception):
    def __init__(self, message: str, raw: str | None = None):
        super().__init__(message)
        self.raw = raw


def _retry_after(value: str | None) -> float | None:
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - time.time())


class OpenAIReflector(PromptedReflector):
    """Reflect through an OpenAI-compatible ``POST {base_url}/chat/completions`` endpoint.

    Args:
        model: the model name the server expects (e.g. ``"gpt-4o-mini"``, or the model a vLLM
            server was started with).
        base_url: the API root, e.g. ``"http://localhost:8000/v1"`` for ``vllm serve``; default
            ``$OPENAI_BASE_URL``, else ``https://api.openai.com/v1``.
        api_key: the bearer token; default ``$OPENAI_API_KEY`` (read from ``api_key_env``). No
            ``Authorization`` header is sent when there is none (local servers). The key is never
            logged, stored in :meth:`fingerprint`, shown in ``repr`` or put in an error message.
        api_key_env: the environment variable the key is read from.
        prompt_template: the prompt, shared with :class:`~ricol_trl.reflectors.HFReflector`.
        temperature: sampling temperature (``0``: deterministic, all samples the same).
        max_tokens: answer budget per step.
        max_concurrency: at most this many requests in flight at once (a thread pool).
        timeout: seconds per request (connect and read).
        max_retries: retries after the first attempt, on connection errors, timeouts, HTTP 429,
            408/409/425 and 5xx. Other HTTP errors (400, 401, 404, ...) and malformed answers are
            not retried. After the last retry the step gets ``Reflection(feedback=None,
            error=...)``.
        backoff: first retry delay in seconds, doubled on every retry (capped at ``max_backoff``)
            with jitter (a uniform factor in [0.5, 1]); a server's ``Retry-After`` header (seconds
            or an HTTP date, capped at ``max_backoff``) takes its place when present.
        max_backoff: the largest delay between two attempts.
        mode: ``"per_step"`` or ``"per_episode"`` (see
            :class:`~ricol_trl.reflectors.prompting.PromptedReflector`).
        seed: sent as the request's ``seed`` (plus the sample index) when not ``None``.
        extra_body: more JSON fields merged into every request (e.g. vLLM's ``top_k``).
        max_feedback_chars: length cut of the parsed feedback.
        name: the reflector's name (default ``"openai"``).

    :attr:`stats` counts ``requests`` (HTTP attempts), ``retries`` and ``failures`` (steps given
    up on).
    """

    def __init__(
        self,
        model: str,
        base_url: str | None = None,
        api_key: str | None = None,
        api_key_env: str = "OPENAI_API_KEY",
        prompt_template: PromptTemplate = DEFAULT_TEMPLATE,
        temperature: float = 0.7,
        max_tokens: int = 64,
        max_concurrency: int = 8,
        timeout: float = 60.0,
        max_retries: int = 4,
        backoff: float = 0.5,
        max_backoff: float = 30.0,
        mode: str = "per_step",
        seed: int | None = None,
        extra_body: dict[str, Any] | None = None,
        max_feedback_chars: int = DEFAULT_MAX_FEEDBACK_CHARS,
        name: str = "openai",
    ):
        super().__init__(prompt_template=prompt_template, mode=mode, max_feedback_chars=max_feedback_chars)
        if not model:
            raise ValueError("model is required (the name the server expects)")
        if max_concurrency < 1:
            raise ValueError("max_concurrency must be >= 1")
        if max_retries < 0:
            raise ValueError("max_retries must be >= 0")
        if timeout <= 0:
            raise ValueError("timeout must be > 0")
        self.model = str(model)
        self.base_url = (base_url or os.environ.get("OPENAI_BASE_URL") or DEFAULT_BASE_URL).rstrip("/")
        self._api_key = api_key if api_key is not None else os.environ.get(api_key_env) or None
        self.temperature = float(temperature)
        self.max_tokens = int(max_tokens)
        self.max_concurrency = int(max_concurrency)
        self.timeout = float(timeout)
        self.max_retries = int(max_retries)
        self.backoff = float(backoff)
        self.max_backoff = float(max_backoff)
        self.seed = seed
        self.extra_body = dict(extra_body or {})
        self.name = name
        self.deterministic = self.temperature == 0
        self._lock = threading.Lock()
        self._rng = random.Random()
        self.stats = {"requests": 0, "retries": 0, "failures": 0}

    @property
    def url(self) -> str:
        """The chat-completions URL."""
        return f"{self.base_url}/chat/completions"

    def config(self) -> dict[str, Any]:
        """The prompt settings plus endpoint, model and sampling settings (never the API key)."""
        out = super().config()
        out.update(
            base_url=self.base_url,
            model=self.model,
            temperature=self.temperature,
            max_tokens=self.max_tokens,
            seed=self.seed,
            extra_body=self.extra_body,
        )
        return out

    def _per_step_tokens(self) -> int:
        return self.max_tokens

    def __repr__(self) -> str:
        return (
            f"OpenAIReflector(model={self.model!r}, base_url={self.base_url!r}, "
            f"api_key={'set' if self._api_key else 'none'}, max_concurrency={self.max_concurrency})"
        )

    # -- HTTP ---------------------------------------------------------------------------------

    def _scrub(self, text: str) -> str:
        if self._api_key and self._api_key in text:
            text = text.replace(self._api_key, "***")
        return text

    def _count(self, key: str) -> None:
        with self._lock:
            self.stats[key] += 1

    def _attempt(self, payload: bytes) -> str:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        request = urllib.request.Request(self.url, data=payload, headers=headers, method="POST")
        self._count("requests")
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as response:
                body = response.read().decode("utf-8", errors="replace")
        except urllib.error.HTTPError as error:
            detail = ""
            try:
                detail = error.read().decode("utf-8", errors="replace")[:200]
            except Exception:  # noqa: BLE001 - the body is only for the message
                pass
            message = f"HTTP {error.code} from {self.url}" + (f": {detail}" if detail else "")
            if error.code in _RETRY_STATUS or error.code >= 500:
                raise _Retryable(message, _retry_after(error.headers.get("Retry-After") if error.headers else None))
            raise _Fatal(message)
        except (socket.timeout, TimeoutError) as error:
            raise _Retryable(f"timeout after {self.timeout:g} s ({type(error).__name__})")
        except urllib.error.URLError as error:
            reason = error.reason
            if isinstance(reason, (socket.timeout, TimeoutError)):
                raise _Retryable(f"timeout after {self.timeout:g} s")
            raise _Retryable(f"connection error: {reason}")
        except (ConnectionError, OSError, http.client.HTTPException) as error:  # reset mid-read, etc.
            raise _Retryable(f"connection error: {error}")
        try:
            data = json.loads(body)
        except ValueError:
            raise _Fatal("malformed response: not JSON", raw=body[:2000])
        if isinstance(data, dict) and "error" in data and not data.get("choices"):
            raise _Fatal(f"error response: {json.dumps(data['error'])[:200]}", raw=body[:2000])
        try:
            content = data["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise _Fatal("malformed response: no choices[0].message.content", raw=body[:2000])
        return "" if content is None else str(content)

    def _delay(self, retry: int, retry_after: float | None) -> float:
        if retry_after is not None:
            return min(retry_after, self.max_backoff)
        base = min(self.backoff * (2**retry), self.max_backoff)
        with self._lock:
            return base * self._rng.uniform(0.5, 1.0)

    def request(self, messages: list[dict[str, str]], sample: int = 0, max_tokens: int | None = None) -> tuple[str | None, str | None]:
        """One chat completion with retries: ``(content, None)`` or ``(raw or None, error)``."""
        body: dict[str, Any] = {
            "model": self.model,
            "messages": messages,
            "temperature": self.temperature,
            "max_tokens": int(max_tokens or self.max_tokens),
        }
        if self.seed is not None:
            body["seed"] = int(self.seed) + int(sample)
        body.update(self.extra_body)
        payload = json.dumps(body).encode("utf-8")
        last = "no attempt made"
        for attempt in range(self.max_retries + 1):
            try:
                return self._attempt(payload), None
            except _Fatal as error:
                self._count("failures")
                return error.raw, self._scrub(str(error))
            except _Retryable as error:
                last = self._scrub(str(error))
                if attempt == self.max_retries:
                    break
                self._count("retries")
                time.sleep(self._delay(attempt, error.retry_after))
        self._count("failures")
        return None, f"gave up after {self.max_retries + 1} attempts: {last}"

    def complete(self, requests, sample: int = 0, max_tokens=None):
        """Send every chat, at most :attr:`max_concurrency` at a time; results in order."""
        if not requests:
            return []
        budgets = list(max_tokens) if max_tokens is not None else [self.max_tokens] * len(requests)
        workers = min(self.max_concurrency, len(requests))
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="reflector") as pool:
            futures = [pool.submit(self.request, m, sample, b) for m, b in zip(requests, budgets)]
            return [f.result() for f in futures]
