"""A reflector that calls any OpenAI-compatible chat-completions endpoint (OpenAI, a vLLM server,
...) through the ``openai`` client library: its async client sends the requests side by side, and
its own timeouts, retries and ``Retry-After`` handling apply to every one of them."""

from __future__ import annotations

import asyncio
import contextvars
import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

from .prompting import DEFAULT_MAX_FEEDBACK_CHARS, DEFAULT_TEMPLATE, PromptedReflector, PromptTemplate

if TYPE_CHECKING:
    import openai

__all__ = ["OpenAIReflector", "DEFAULT_BASE_URL"]

#: Used when neither ``base_url`` nor ``$OPENAI_BASE_URL`` is set.
DEFAULT_BASE_URL = "https://api.openai.com/v1"

# The HTTP attempts of the chat completion that runs in the current asyncio task: the HTTP
# client's request hook appends to it, so the retries the openai client makes are counted.
_ATTEMPTS: contextvars.ContextVar[list[int] | None] = contextvars.ContextVar("ricol_openai_attempts", default=None)

# Stands in for a missing key (the client requires one); the Authorization header is then
# omitted from every request.
_NO_KEY = "no-api-key"


def _openai():
    """The ``openai`` module, imported on first use (``import ricol_trl.reflectors`` stays light)."""
    import openai

    return openai


def _retried(error: Exception) -> bool:
    """Whether the openai client retries this error (connection errors, timeouts, HTTP 408, 409,
    429 and 5xx)."""
    openai = _openai()
    if isinstance(error, openai.APIConnectionError):  # APITimeoutError is one
        return True
    return isinstance(error, openai.APIStatusError) and (error.status_code in (408, 409, 429) or error.status_code >= 500)


class OpenAIReflector(PromptedReflector):
    """Reflect through an OpenAI-compatible ``POST {base_url}/chat/completions`` endpoint.

    The requests go through ``openai.AsyncOpenAI``: at most ``max_concurrency`` of them in flight,
    each with the client's timeout and its retries (connection errors, timeouts, HTTP 408, 409, 429
    and 5xx, with exponential backoff and jitter; a server's ``Retry-After`` is honoured up to the
    client's cap). :meth:`complete` is synchronous: it runs the requests on an event loop of its own
    (on a separate thread when the caller already runs one, as a notebook does).

    Args:
        model: the model name the server expects (e.g. ``"gpt-4o-mini"``, or the model a vLLM
            server was started with).
        base_url: the API root, e.g. ``"http://localhost:8000/v1"`` for ``vllm serve``; default
            ``$OPENAI_BASE_URL``, else ``https://api.openai.com/v1``.
        api_key: the bearer token; default ``$OPENAI_API_KEY`` (read from ``api_key_env``). No
            ``Authorization`` header is sent when there is none (local servers). The key is never
            logged, stored in :meth:`fingerprint`, shown in ``repr`` or put in an error message.
        api_key_env: the environment variable the key is read from.
        prompt_template: the prompt, shared with :class:`~ricol_trl.reflectors.HFReflector`
            (:data:`~ricol_trl.reflectors.HINDSIGHT_TEMPLATE` with ``mode="per_episode"``: the
            whole trajectory text, one request per episode, the best action of every step read
            back as :class:`~ricol_trl.reflectors.BabyAITrajectoryReflector`'s feedback).
        temperature: sampling temperature (``0``: deterministic, all samples the same).
        max_tokens: answer budget per step.
        max_concurrency: at most this many requests in flight at once.
        timeout: seconds per HTTP attempt (the openai client's ``timeout``).
        max_retries: retries after the first attempt (the openai client's ``max_retries``). Other
            HTTP errors (400, 401, 404, ...) and malformed answers are not retried. A step whose
            request failed gets ``Reflection(feedback=None, error=...)``.
        mode: ``"per_step"`` or ``"per_episode"`` (see
            :class:`~ricol_trl.reflectors.prompting.PromptedReflector`).
        seed: sent as the request's ``seed`` (plus the sample index) when not ``None``.
        extra_body: more JSON fields merged into every request (e.g. vLLM's ``top_k``).
        max_feedback_chars: length cut of the parsed feedback.
        name: the reflector's name (default ``"openai"``).

    :attr:`stats` counts ``requests`` (HTTP attempts), ``retries`` and ``failures`` (steps given
    up on).
    """

    runs_in_process = False   # its client and event loop must not be forked: with a time limit it runs in a thread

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
            raise ValueError(f"max_concurrency must be >= 1, got {max_concurrency}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        if not timeout > 0:
            raise ValueError(f"timeout must be > 0 seconds, got {timeout}")
        if max_tokens < 1:
            raise ValueError(f"max_tokens must be >= 1, got {max_tokens}")
        self.base_url = (base_url or os.environ.get("OPENAI_BASE_URL") or DEFAULT_BASE_URL).rstrip("/")
        if not self.base_url.startswith(("http://", "https://")):
            raise ValueError(f"base_url must start with http:// or https://, got {self.base_url!r}")
        self.model = str(model)
        self._api_key = api_key if api_key is not None else os.environ.get(api_key_env) or None
        self.temperature = float(temperature)
        self.max_tokens = int(max_tokens)
        self.max_concurrency = int(max_concurrency)
        self.timeout = float(timeout)
        self.max_retries = int(max_retries)
        self.seed = seed
        self.extra_body = dict(extra_body or {})
        self.name = name
        self.deterministic = self.temperature == 0
        self._lock = threading.Lock()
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

    # -- the client -----------------------------------------------------------------------------

    def _scrub(self, text: str) -> str:
        if self._api_key and self._api_key in text:
            text = text.replace(self._api_key, "***")
        return text

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.stats[key] += n

    async def _on_request(self, request) -> None:
        """The HTTP client's request hook: runs before every attempt, retries included."""
        self._count("requests")
        attempts = _ATTEMPTS.get()
        if attempts is not None:
            attempts.append(1)

    def client(self) -> openai.AsyncOpenAI:
        """A new ``openai.AsyncOpenAI`` for this endpoint, with the timeout, the retries and the
        request counter (the caller closes it; :meth:`complete` makes one per call)."""
        openai = _openai()
        return openai.AsyncOpenAI(
            api_key=self._api_key or _NO_KEY,
            base_url=self.base_url,
            timeout=self.timeout,
            max_retries=self.max_retries,
            http_client=openai.DefaultAsyncHttpxClient(event_hooks={"request": [self._on_request]}),
        )

    def _error_text(self, error: Exception) -> str:
        openai = _openai()
        if isinstance(error, openai.APITimeoutError):
            return f"timeout after {self.timeout:g} s"
        if isinstance(error, openai.APIConnectionError):
            return f"connection error: {error.__cause__ or error}"
        if isinstance(error, openai.APIStatusError):
            detail = error.response.text[:200] if error.response is not None else ""
            return f"HTTP {error.status_code} from {self.url}" + (f": {detail}" if detail else "")
        return f"{type(error).__name__}: {error}"

    def _content(self, response) -> tuple[str | None, str | None]:
        """The answer of a 200 response: ``(content, None)``, or ``(body, error)`` when malformed."""
        body = response.text
        try:
            completion = response.parse()
        except ValueError:
            return body[:2000], "malformed response: not JSON"
        choices = getattr(completion, "choices", None)
        if not choices:
            extra = getattr(completion, "model_extra", None) or {}
            if "error" in extra:
                return body[:2000], self._scrub(f"error response: {json.dumps(extra['error'], default=str)[:200]}")
            return body[:2000], "malformed response: no choices[0].message.content"
        try:
            content = choices[0].message.content
        except (AttributeError, IndexError, TypeError):
            return body[:2000], "malformed response: no choices[0].message.content"
        return ("" if content is None else str(content)), None

    async def _chat(self, client, limit, messages, sample: int, max_tokens: int) -> tuple[str | None, str | None]:
        openai = _openai()
        attempts: list[int] = []
        _ATTEMPTS.set(attempts)  # this task's own counter
        options: dict[str, Any] = dict(model=self.model, messages=messages, temperature=self.temperature,
                                       max_tokens=int(max_tokens))
        if self.seed is not None:
            options["seed"] = int(self.seed) + int(sample)
        if self.extra_body:
            options["extra_body"] = self.extra_body
        if not self._api_key:
            options["extra_headers"] = {"Authorization": openai.omit}
        async with limit:
            try:
                response = await client.chat.completions.with_raw_response.create(**options)
            except openai.APIError as error:
                answer = None, self._scrub(self._error_text(error))
                if _retried(error) and len(attempts) > 1:
                    answer = None, f"gave up after {len(attempts)} attempts: {answer[1]}"
            else:
                answer = self._content(response)
        self._count("retries", max(0, len(attempts) - 1))
        if answer[1] is not None:
            self._count("failures")
        return answer

    async def _complete(self, requests, sample: int, budgets: list[int]) -> list[tuple[str | None, str | None]]:
        limit = asyncio.Semaphore(self.max_concurrency)
        async with self.client() as client:
            chats = [self._chat(client, limit, m, sample, b) for m, b in zip(requests, budgets)]
            return list(await asyncio.gather(*chats))

    def complete(self, requests, sample: int = 0, max_tokens=None):
        """Send every chat, at most :attr:`max_concurrency` at a time: ``(content, None)`` or
        ``(raw body or None, error)`` per chat, in order."""
        if not requests:
            return []
        budgets = [int(b) for b in max_tokens] if max_tokens is not None else [self.max_tokens] * len(requests)
        if len(budgets) != len(requests):
            raise ValueError(f"{len(budgets)} max_tokens for {len(requests)} requests")
        try:
            asyncio.get_running_loop()
        except RuntimeError:  # the usual case: no event loop in this thread
            return asyncio.run(self._complete(requests, sample, budgets))
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="reflector") as pool:
            return pool.submit(asyncio.run, self._complete(requests, sample, budgets)).result()

    def request(self, messages: list[dict[str, str]], sample: int = 0, max_tokens: int | None = None) -> tuple[str | None, str | None]:
        """One chat completion (with the client's retries): ``(content, None)`` or ``(raw or None, error)``."""
        return self.complete([messages], sample=sample, max_tokens=[max_tokens or self.max_tokens])[0]
