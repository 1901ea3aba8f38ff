"""A vision-language model behind an OpenAI-compatible chat-completions server (what vLLM, llama.cpp's
server, Ollama and TGI serve): each prompt image goes as a base64 JPEG data URL with the instruction,
requests run with bounded concurrency, transient failures (connection errors, timeouts, HTTP 429 / 5xx,
unparseable answers) are retried with exponential backoff, and every answer is cached by the caller
(`CaptionCache`) so a resumed run never asks twice. Only the standard library speaks HTTP here."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

API_KEY_ENV = "LIFTGS_CAPTIONER_API_KEY"  # sent as a bearer token when set; never stored


class CaptionerError(Exception):
    """A captioner that cannot answer: unreachable, refusing, or answering what is not a caption."""


@dataclass(frozen=True)
class ServerOptions:
    """model: the served model's name ("" = the first the server lists); concurrency: requests in flight;
    retries: tries after the first; timeout_s: per request; backoff_s: first wait, doubled per retry."""

    model: str = ""
    concurrency: int = 4
    retries: int = 4
    timeout_s: float = 120.0
    backoff_s: float = 1.0


def jpeg_data_url(image: np.ndarray, quality: int = 90) -> str:
    """[H,W,3] uint8 RGB -> "data:image/jpeg;base64,..."."""
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise CaptionerError("cannot JPEG-encode a prompt image")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


class ServerCaptioner:
    """The chat-completions endpoint under `url` (the API base, e.g. http://host:8000/v1), checked at
    open: it must answer GET {url}/models and serve `options.model`."""

    kind = "server"

    def __init__(self, url: str, options: ServerOptions, prompt: str):
        self.url = url.rstrip("/")
        self.options = options
        self.prompt = prompt
        try:
            listing = self._request("GET", "/models", None, retries=1)
        except CaptionerError as exc:
            raise CaptionerError(
                f"{self.url}: captioner server unreachable or not OpenAI-compatible: {exc}"
            ) from None
        served = [m.get("id") for m in listing.get("data", []) if isinstance(m, dict)]
        if options.model and served and options.model not in served:
            raise CaptionerError(f"{self.url}: serves {', '.join(map(str, served))}, not {options.model!r}")
        if not options.model and not served:
            raise CaptionerError(f"{self.url}: lists no model; name one with --captioner-model")
        self.model = options.model or str(served[0])

    def identity(self) -> dict[str, Any]:
        """The provenance of this captioner: kind, server URL and model name (no credentials)."""
        return {"kind": self.kind, "url": self.url, "model": self.model}

    def cache_key(self, data_url: str, max_tokens: int) -> str:
        """What identifies one request's answer: model, prompt, token cap and the image."""
        h = hashlib.sha256()
        for part in (self.url, self.model, self.prompt, str(max_tokens), data_url):
            h.update(part.encode())
            h.update(b"\0")
        return h.hexdigest()

    def caption_urls(self, data_urls: list[str], max_tokens: int) -> list[str | CaptionerError]:
        """Raw captions of JPEG data URLs, `options.concurrency` requests at a time, in order; a request
        that failed after its retries gives its CaptionerError in its place (the others' answers are
        still worth keeping)."""

        def ask(url: str) -> str | CaptionerError:
            try:
                return self._ask(url, max_tokens)
            except CaptionerError as exc:
                return exc

        with ThreadPoolExecutor(max_workers=max(1, self.options.concurrency)) as pool:
            return list(pool.map(ask, data_urls))

    def _ask(self, data_url: str, max_tokens: int) -> str:
        body = {
            "model": self.model,
            "messages": [
                {
                    "role": "user",
                    "content": [
                        {"type": "text", "text": self.prompt},
                        {"type": "image_url", "image_url": {"url": data_url}},
                    ],
                }
            ],
            "max_tokens": max_tokens,
            "temperature": 0,
        }
        answer = self._request(
            "POST", "/chat/completions", body, retries=self.options.retries, parse=_content
        )
        return answer

    def _request(self, method: str, path: str, body: dict | None, retries: int, parse: Any = None) -> Any:
        """One JSON request, retried `retries` times on transient failures; `parse` turns the decoded
        JSON into the answer (a ValueError there counts as a garbage answer and is retried)."""
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(API_KEY_ENV)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        data = json.dumps(body).encode() if body is not None else None
        wait, problem = self.options.backoff_s, ""
        for attempt in range(retries + 1):
            if attempt:
                time.sleep(wait)
                wait *= 2
            request = urllib.request.Request(self.url + path, data=data, headers=headers, method=method)
            try:
                with urllib.request.urlopen(request, timeout=self.options.timeout_s) as response:
                    raw = response.read()
            except urllib.error.HTTPError as exc:
                detail = exc.read()[:200].decode(errors="replace")
                problem = f"HTTP {exc.code} from {method} {path}: {detail}"
                if exc.code == 429 or exc.code >= 500:
                    continue
                raise CaptionerError(problem) from None
            except (urllib.error.URLError, TimeoutError, ConnectionError, OSError) as exc:
                problem = f"{method} {path}: {getattr(exc, 'reason', exc)}"
                continue
            try:
                decoded = json.loads(raw)
                return parse(decoded) if parse else decoded
            except (ValueError, KeyError, IndexError, TypeError) as exc:
                problem = f"{method} {path}: not a chat-completions answer ({exc}): {raw[:120]!r}"
                continue
        raise CaptionerError(f"{problem} (after {retries + 1} tries)")


def _content(answer: Any) -> str:
    """The text of a chat-completions answer: choices[0].message.content, a string or a list of text
    parts."""
    content = answer["choices"][0]["message"]["content"]
    if isinstance(content, list):
        content = " ".join(p.get("text", "") for p in content if isinstance(p, dict))
    if not isinstance(content, str):
        raise ValueError("message content is not text")
    return content
