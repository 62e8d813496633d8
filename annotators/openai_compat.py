"""The `openai` annotator: a VLM behind any OpenAI-compatible chat-completions server (vLLM, hosted APIs).

Each request is one user message: the template's text, the last k frames (and the goal photo) as base64 JPEG data
URLs, the rest of the text. Requests of a batch go concurrently on a thread pool of `max_in_flight` threads sharing
one httpx2 client whose connection pool has the same size, so the server never sees more than `max_in_flight`
requests from one build process. 429, 5xx, timeouts and dropped connections are retried with exponential backoff
and full jitter (honouring Retry-After), other 4xx never. Every answer is validated; a failure becomes
`AnnotationResponse.error` (timeout, connection, http_<status>, malformed, empty, truncated), with a diagnostic
excerpt as its text, and is never cached. Validated answers are cached on disk by the sha256 of the request body
(canonical JSON).
The build (not this class) holds failures against `error_budget` as units finish, whatever executor runs them.
The API key is read from the environment variable the recipe names and never logged or written.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import random
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import httpx2
import numpy as np

from annotators.base import AnnotatorUnavailable, ErrorBudget, register_annotator
from annotators.cache import AnswerCache, canonical_json
from annotators.prompt import DEFAULT_TEMPLATE, MAX_HISTORY_FRAMES, PromptTemplate
from annotators.records import AnnotationRequest, AnnotationResponse, AnnotatorIdentity

_EXCERPT_CHARS = 300  # of a failed answer's body, kept for the drop ledger
_SCRUBBED_BYTES = 1 << 16  # the part of a failed body scrubbed of the key before the excerpt is cut from it
_PROBE_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class OpenAIOptions:
    base_url: str = "http://127.0.0.1:8000/v1"  # up to and including /v1
    model: str = "Qwen/Qwen2.5-VL-72B-Instruct"
    api_key_env: str | None = None  # NAME of the environment variable holding the key; None sends no key
    max_in_flight: int = 16  # concurrent requests per build process (x --workers for the whole build)
    timeout_s: float = 120.0  # per request attempt (connect, and between bytes of the answer)
    max_retries: int = 4  # extra attempts after a 429, 5xx, timeout or dropped connection
    backoff_base_s: float = 1.0  # attempt n waits uniform(0, min(cap, base * 2**(n-1)))
    backoff_cap_s: float = 30.0
    temperature: float = 0.2
    max_tokens: int = 512
    seed: int | None = 0  # sent as the sampling seed; None sends none
    frames: int = 10  # the last k egocentric frames sent as images (the paper: 10)
    grounding_hints: bool = False  # add the simulator's facts about the current view to the prompt
    template: str = DEFAULT_TEMPLATE  # a file in annotators/templates/
    jpeg_quality: int = 90
    cache_dir: str | None = None  # None: inside the build's output directory
    error_budget: float = 0.1  # fraction (0, 1) or whole count (>= 1) of failed requests that stops the build

    def __post_init__(self) -> None:
        checks = [
            (self.base_url.startswith(("http://", "https://")), "base_url: must start with http:// or https://"),
            (bool(self.model), "model: must not be empty"),
            (self.api_key_env is None or bool(self.api_key_env.strip()), "api_key_env: must name a variable"),
            (self.max_in_flight >= 1, "max_in_flight: must be >= 1"),
            (self.timeout_s > 0, "timeout_s: must be > 0"),
            (self.max_retries >= 0, "max_retries: must be >= 0"),
            (self.backoff_base_s >= 0, "backoff_base_s: must be >= 0"),
            (self.backoff_cap_s >= self.backoff_base_s, "backoff_cap_s: must be >= backoff_base_s"),
            (self.temperature >= 0, "temperature: must be >= 0"),
            (self.max_tokens >= 1, "max_tokens: must be >= 1"),
            (1 <= self.frames <= MAX_HISTORY_FRAMES, f"frames: must be in [1, {MAX_HISTORY_FRAMES}]"),
            (1 <= self.jpeg_quality <= 100, "jpeg_quality: must be in [1, 100]"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        ErrorBudget(self.error_budget)
        PromptTemplate.load(self.template)


def jpeg_data_url(rgb: np.ndarray, quality: int) -> str:
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return "data:image/jpeg;base64," + base64.b64encode(encoded.tobytes()).decode()


@dataclass(frozen=True)
class _Attempt:
    text: str
    error: str | None = None
    retryable: bool = False
    retry_after_s: float | None = None


def _excerpt(text: str, scrub: Callable[[str], str]) -> str:
    """The start of a failed answer for the ledger, scrubbed *before* it is cut: a key cut in two is still a key."""
    return scrub(text)[:_EXCERPT_CHARS]


def validate_answer(body: bytes, scrub: Callable[[str], str] = str) -> _Attempt:
    """A 200 answer's body -> its text, or the reason it is unusable (malformed, empty, truncated)."""
    excerpt = _excerpt(body[:_SCRUBBED_BYTES].decode(errors="replace"), scrub)
    try:
        data = json.loads(body)
    except (ValueError, RecursionError):
        return _Attempt(excerpt, "malformed")
    choices = data.get("choices") if isinstance(data, dict) else None
    choice = choices[0] if isinstance(choices, list) and choices else None
    message = choice.get("message") if isinstance(choice, dict) else None
    if not isinstance(message, dict) or not isinstance(message.get("content", ""), str | None):
        return _Attempt(excerpt, "malformed")
    text = message.get("content") or ""
    if choice.get("finish_reason") == "length":
        return _Attempt(_excerpt(text, scrub), "truncated")
    if not text.strip():
        return _Attempt("", "empty")
    return _Attempt(text)


def _retry_after(response: httpx2.Response) -> float | None:
    try:
        return max(0.0, float(response.headers.get("retry-after", "")))
    except ValueError:
        return None


@register_annotator("openai")
class OpenAICompatAnnotator:
    Options = OpenAIOptions
    VERSION = "1.0.0"

    def __init__(self, options: OpenAIOptions, workspace: Path | None = None) -> None:
        self.options = options
        self.template = PromptTemplate.load(options.template)
        self.error_budget = ErrorBudget(options.error_budget)
        cache_dir = Path(options.cache_dir) if options.cache_dir else workspace / "cache" if workspace else None
        self.cache = AnswerCache(cache_dir) if cache_dir else None
        self._base = options.base_url.rstrip("/")
        self._rng = random.Random()  # jitter only: timing, never content

    @property
    def identity(self) -> AnnotatorIdentity:
        return AnnotatorIdentity("openai", self.VERSION, self.options.model, self.template.hash)

    def _api_key(self) -> str | None:
        name = self.options.api_key_env
        if name is None:
            return None
        key = (os.environ.get(name) or "").strip()  # a key pasted with its newline is still the key
        if not key:
            raise AnnotatorUnavailable(f"environment variable {name} (annotator.options.api_key_env) is not set")
        if not key.isprintable() or any(c.isspace() for c in key):
            raise AnnotatorUnavailable(f"environment variable {name} (annotator.options.api_key_env) holds white "
                                       "space or control characters inside the key")
        return key

    def _client(self, connections: int, timeout_s: float) -> httpx2.Client:
        key = self._api_key()
        return httpx2.Client(
            headers={"Authorization": f"Bearer {key}"} if key else {},
            timeout=httpx2.Timeout(timeout_s, connect=min(timeout_s, _PROBE_TIMEOUT_S)),
            limits=httpx2.Limits(max_connections=connections, max_keepalive_connections=connections),
        )

    def probe(self) -> None:
        """GET /models: the server must answer, accept the key, and (when it lists models) serve ours."""
        where = f"the annotation server at {self._base}"
        try:
            with self._client(1, min(self.options.timeout_s, _PROBE_TIMEOUT_S)) as client:
                response = client.get(f"{self._base}/models")
        except httpx2.TransportError as error:
            raise AnnotatorUnavailable(f"cannot reach {where} ({type(error).__name__}); start it or fix "
                                       "annotator.options.base_url") from None
        if response.status_code in (401, 403):
            source = f"${self.options.api_key_env}" if self.options.api_key_env else "none set (api_key_env)"
            raise AnnotatorUnavailable(f"{where} refused the API key ({source}): HTTP {response.status_code}")
        if response.status_code != 200:
            return  # reachable; not every compatible server lists its models
        try:
            served = [m["id"] for m in response.json()["data"]]
        except (ValueError, KeyError, TypeError):
            return
        if served and self.options.model not in served:
            raise AnnotatorUnavailable(f"{where} does not serve model {self.options.model!r} "
                                       f"(it serves: {', '.join(map(str, served))})")

    def request_body(self, request: AnnotationRequest) -> dict[str, Any]:
        options = self.options
        prompt = self.template.compose(request, options.frames, options.grounding_hints)
        images = [{"type": "image_url", "image_url": {"url": jpeg_data_url(image, options.jpeg_quality)}}
                  for image in prompt.images]
        content = [{"type": "text", "text": prompt.before_images}, *images,
                   {"type": "text", "text": prompt.after_images}]
        body: dict[str, Any] = {
            "model": options.model,
            "messages": [{"role": "user", "content": content}],
            "temperature": options.temperature,
            "max_tokens": options.max_tokens,
        }
        if options.seed is not None:
            body["seed"] = options.seed
        return body

    def annotate(self, requests: Sequence[AnnotationRequest]) -> list[AnnotationResponse]:
        if not requests:
            return []
        threads = min(self.options.max_in_flight, len(requests))
        # one thread composes and encodes the bodies ahead of the senders, so a sender's slot is spent on the wire
        with self._client(threads, self.options.timeout_s) as client, ThreadPoolExecutor(1) as composer, \
                ThreadPoolExecutor(threads) as senders:
            payloads = [composer.submit(lambda r: canonical_json(self.request_body(r)), r) for r in requests]
            return list(senders.map(lambda r, p: self._answer(client, r.request_id, p.result()), requests, payloads))

    def _answer(self, client: httpx2.Client, request_id: str, payload: bytes) -> AnnotationResponse:
        key = hashlib.sha256(payload).hexdigest()
        if self.cache is not None and (cached := self.cache.get(key)) is not None:
            return AnnotationResponse(request_id, cached)
        attempt = self._send(client, payload)
        for retry in range(1, self.options.max_retries + 1):
            if not attempt.retryable:
                break
            time.sleep(self._backoff(retry, attempt.retry_after_s))
            attempt = self._send(client, payload)
        if attempt.error is None and self.cache is not None:
            self.cache.put(key, attempt.text)
        return AnnotationResponse(request_id, self._scrub(attempt.text), attempt.error)

    def _backoff(self, retry: int, retry_after_s: float | None) -> float:
        cap = self.options.backoff_cap_s
        jittered = self._rng.uniform(0, min(cap, self.options.backoff_base_s * 2 ** (retry - 1)))
        return min(cap, max(jittered, retry_after_s or 0.0))

    def _send(self, client: httpx2.Client, payload: bytes) -> _Attempt:
        try:
            response = client.post(f"{self._base}/chat/completions", content=payload,
                                   headers={"Content-Type": "application/json"})
        except httpx2.TimeoutException:
            return _Attempt("", "timeout", retryable=True)
        except httpx2.TransportError:
            return _Attempt("", "connection", retryable=True)
        status = response.status_code
        if status == 200:
            return validate_answer(response.content, self._scrub)
        excerpt = _excerpt(response.content[:_SCRUBBED_BYTES].decode(errors="replace"), self._scrub)
        retryable = status == 429 or status >= 500
        return _Attempt(excerpt, f"http_{status}", retryable, _retry_after(response) if retryable else None)

    def _scrub(self, text: str) -> str:
        """A server may echo request headers in an error body; the key never reaches the ledger."""
        key = (os.environ.get(self.options.api_key_env) or "").strip() if self.options.api_key_env else ""
        return text.replace(key, "***") if key else text
