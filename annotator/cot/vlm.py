"""An OpenAI-compatible chat-completions client (vLLM, SGLang, Ollama) with a disk cache.

- One request = one prompt + one image, sent as a base64 data URL in a user message.
- Answers are cached on disk under ``<cache_dir>/<key[:2]>/<key>.json``, ``key`` = SHA-256 of the
  model, the prompt, the image bytes and ``max_tokens``: a rerun (or another stage output) reuses
  them with no request. Only well-formed answers are cached.
- Transport failures (refused, timeout, HTTP 429/5xx) are retried ``max_retries`` times with
  exponential backoff; still failing, or any other HTTP error (401, 404 ...), raises ``GeneratorError``
  naming the URL and what to do. A malformed answer (not JSON, no choices, empty content, or text
  that contains a CoT section tag) is returned as ``None``: the caller falls back to the template.
- Requests run on ``concurrency`` threads; only the standard library is used (urllib).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from annotator.config import OpenAIConfig
from annotator.errors import GeneratorError
from annotator.workdir import atomic_write_json

_RETRY_HTTP = {408, 429, 500, 502, 503, 504}
_TAGS = ("SCENE:", "TASK:", "FEEDBACK:", "PLAN:", "SUBTASK:", "FUTURE OBJECTS:", "FUTURE STATE:")


class _Stopped(Exception):
    """Another request already failed: this one is not sent."""


@dataclass(frozen=True)
class VlmRequest:
    prompt: str
    image: bytes
    # MIME type of ``image`` ("image/jpeg" or "image/png").
    media_type: str = "image/jpeg"


@dataclass
class VlmCounters:
    requests: int = 0  # HTTP attempts made
    cache_hits: int = 0
    malformed: int = 0


def request_key(model: str, max_tokens: int, req: VlmRequest) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"model": model, "prompt": req.prompt, "max_tokens": max_tokens,
                         "media_type": req.media_type}, sort_keys=True).encode())
    h.update(hashlib.sha256(req.image).digest())
    return h.hexdigest()


def chat_payload(model: str, max_tokens: int, req: VlmRequest) -> dict[str, Any]:
    url = f"data:{req.media_type};base64," + base64.b64encode(req.image).decode("ascii")
    return {
        "model": model,
        "messages": [{"role": "user", "content": [
            {"type": "image_url", "image_url": {"url": url}},
            {"type": "text", "text": req.prompt},
        ]}],
        "max_tokens": max_tokens,
        "temperature": 0.0,
    }


def parse_answer(body: bytes) -> str | None:
    """The assistant's text on one line, or None when the answer is malformed or empty."""
    try:
        data = json.loads(body)
        content = data["choices"][0]["message"]["content"]
    except (ValueError, KeyError, IndexError, TypeError):
        return None
    if isinstance(content, list):  # some servers answer with content parts
        content = " ".join(p.get("text", "") for p in content if isinstance(p, dict))
    if not isinstance(content, str):
        return None
    text = " ".join(content.split())
    if not text or any(tag in text for tag in _TAGS):
        return None
    return text


class VlmClient:
    """Answers ``VlmRequest``s from the cache or the server (see the module docstring)."""

    def __init__(self, cfg: OpenAIConfig, cache_dir: Path, where: str = "[cot.openai]",
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.cfg = cfg
        self.cache_dir = Path(cache_dir)
        self.where = where
        self.counters = VlmCounters()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sleep = sleep
        self.url = cfg.base_url.rstrip("/") + "/chat/completions"
        key = os.environ.get(cfg.api_key_env, "") if cfg.api_key_env else ""
        self._headers = {"Content-Type": "application/json"}
        if key:
            self._headers["Authorization"] = f"Bearer {key}"

    def _cache_path(self, key: str) -> Path:
        return self.cache_dir / key[:2] / f"{key}.json"

    def cached(self, req: VlmRequest) -> str | None:
        path = self._cache_path(request_key(self.cfg.model, self.cfg.max_tokens, req))
        if not path.is_file():
            return None
        try:
            content = json.loads(path.read_text(encoding="utf-8"))["content"]
        except (ValueError, KeyError, TypeError):
            return None  # a damaged cache entry is asked again and rewritten
        return content if isinstance(content, str) and content else None

    def answer_all(self, reqs: Sequence[VlmRequest]) -> list[str | None]:
        """One answer per request (None = malformed), cached ones first, the rest on the thread pool."""
        out: list[str | None] = [None] * len(reqs)
        todo = []
        for i, req in enumerate(reqs):
            hit = self.cached(req)
            if hit is not None:
                out[i] = hit
                self.counters.cache_hits += 1
            else:
                todo.append(i)
        unique: dict[str, int] = {}
        for i in todo:
            unique.setdefault(request_key(self.cfg.model, self.cfg.max_tokens, reqs[i]), i)
        if unique:
            pool = ThreadPoolExecutor(max_workers=self.cfg.concurrency, thread_name_prefix="vlm")
            results: dict[str, str | None] = {}
            error: BaseException | None = None
            try:
                futures = {k: pool.submit(self._ask, reqs[i]) for k, i in unique.items()}
                for k, f in futures.items():
                    try:
                        results[k] = f.result()
                    except _Stopped:
                        continue
                    except BaseException as err:  # the first real failure stops the others
                        self._stop.set()
                        error = error or err
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
            if error is not None:
                raise error
            for i in todo:
                out[i] = results[request_key(self.cfg.model, self.cfg.max_tokens, reqs[i])]
        return out

    def _ask(self, req: VlmRequest) -> str | None:
        body = json.dumps(chat_payload(self.cfg.model, self.cfg.max_tokens, req)).encode()
        try:
            return self._attempts(req, body)
        except GeneratorError:
            self._stop.set()
            raise

    def _attempts(self, req: VlmRequest, body: bytes) -> str | None:
        last = ""
        for attempt in range(self.cfg.max_retries):
            if attempt:
                self._sleep(self.cfg.backoff_s * 2 ** (attempt - 1))
            if self._stop.is_set():
                raise _Stopped
            with self._lock:
                self.counters.requests += 1
            http = urllib.request.Request(self.url, data=body, headers=self._headers, method="POST")
            try:
                with urllib.request.urlopen(http, timeout=self.cfg.timeout_s) as resp:  # noqa: S310
                    raw = resp.read()
            except urllib.error.HTTPError as err:
                if err.code not in _RETRY_HTTP:
                    raise GeneratorError(
                        f"{self.where} base_url: {self.url} answered HTTP {err.code} ({err.reason}) for model "
                        f"'{self.cfg.model}'; check base_url, model and the key in ${self.cfg.api_key_env}"
                    ) from err
                last = f"HTTP {err.code}"
                continue
            except (urllib.error.URLError, TimeoutError, ConnectionError, OSError) as err:
                last = str(getattr(err, "reason", err))
                continue
            text = parse_answer(raw)
            if text is None:
                with self._lock:
                    self.counters.malformed += 1
                return None
            atomic_write_json(self._cache_path(request_key(self.cfg.model, self.cfg.max_tokens, req)),
                              {"model": self.cfg.model, "prompt": req.prompt, "content": text})
            return text
        raise GeneratorError(
            f"{self.where} base_url: {self.url} failed {self.cfg.max_retries} times ({last}); start the "
            f"server or set [cot] generator = \"template\""
        )
