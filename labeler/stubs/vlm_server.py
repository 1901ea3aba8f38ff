"""A loopback stand-in for an OpenAI-compatible VLM server (tests, `make bench`): GET /v1/models and
POST /v1/chat/completions, answering each image with the stub captioner bundle's caption. It serves at
most `max_requests` requests and stops by itself after `idle_s` seconds without one. `faults` scripts
failures for the error-path tests: a list of "http-500", "garbage", "empty" or "slow" consumed one per
chat request before normal answers resume."""

from __future__ import annotations

import base64
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from liftgs.labeler.captioner.hf_onnx import OnnxCaptioner

MODEL_NAME = "liftgs-stub-vlm"


class StubVlmServer:
    """Start with `with StubVlmServer(bundle) as server:`; server.url is the API base (…/v1)."""

    def __init__(
        self,
        bundle: Path,
        max_requests: int = 10_000,
        idle_s: float = 60.0,
        faults: list[str] | None = None,
        delay_s: float = 0.0,
    ):
        self.captioner = OnnxCaptioner(bundle, threads=1)
        self.max_requests = max_requests
        self.idle_s = idle_s
        self.faults = list(faults or [])
        self.delay_s = delay_s
        self.requests = 0
        self.chat_requests = 0
        self.in_flight = 0
        self.max_in_flight = 0
        self.lock = threading.Lock()
        self.last = time.monotonic()
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), self._handler())
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self._threads: list[threading.Thread] = []

    def __enter__(self) -> StubVlmServer:
        serve = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        watch = threading.Thread(target=self._watch, daemon=True)
        self._threads = [serve, watch]
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()

    def _watch(self) -> None:
        while True:
            time.sleep(0.1)
            with self.lock:
                idle = time.monotonic() - self.last > self.idle_s
                spent = self.requests >= self.max_requests and self.in_flight == 0
            if idle or spent:
                threading.Thread(target=self.httpd.shutdown, daemon=True).start()
                return

    def answer(self, body: dict[str, Any]) -> str:
        """The stub caption of the request's image."""
        parts = body["messages"][-1]["content"]
        url = next(p["image_url"]["url"] for p in parts if p.get("type") == "image_url")
        data = base64.b64decode(url.split(",", 1)[1])
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        with self.lock:  # one onnxruntime call at a time, like one GPU
            return self.captioner.caption([rgb], int(body.get("max_tokens", 20)))[0]

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        return type("Handler", (_StubHandler,), {"stub": self})


class _StubHandler(BaseHTTPRequestHandler):
    """One request to the stub server `stub` (set per server by StubVlmServer._handler)."""

    stub: StubVlmServer

    def log_message(self, *args: Any) -> None:
        return

    def _send(self, code: int, payload: bytes, kind: str = "application/json") -> None:
        self.send_response(code)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)

    def _enter(self) -> bool:
        with self.stub.lock:
            self.stub.last = time.monotonic()
            if self.stub.requests >= self.stub.max_requests:
                return False
            self.stub.requests += 1
            self.stub.in_flight += 1
            self.stub.max_in_flight = max(self.stub.max_in_flight, self.stub.in_flight)
        return True

    def _leave(self) -> None:
        with self.stub.lock:
            self.stub.in_flight -= 1

    def do_GET(self) -> None:
        self._serve(self._models)

    def do_POST(self) -> None:
        self._serve(self._chat)

    def _serve(self, answer: Any) -> None:
        """Count the request in flight while it is answered; leave before the reply is sent (a
        client's next request can follow the reply at once)."""
        if not self._enter():
            return self._send(503, b'{"error": "request budget spent"}')
        try:
            reply = answer()
        finally:
            self._leave()
        self._send(*reply)

    def _models(self) -> tuple[int, bytes]:
        if self.path.rstrip("/") != "/v1/models":
            return 404, b'{"error": "not found"}'
        listing = {"object": "list", "data": [{"id": MODEL_NAME, "object": "model"}]}
        return 200, json.dumps(listing).encode()

    def _chat(self) -> tuple[int, bytes] | tuple[int, bytes, str]:
        body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
        if self.path.rstrip("/") != "/v1/chat/completions":
            return 404, b'{"error": "not found"}'
        with self.stub.lock:
            self.stub.chat_requests += 1
            fault = self.stub.faults.pop(0) if self.stub.faults else None
        if self.stub.delay_s:
            time.sleep(self.stub.delay_s)
        if fault == "http-500":
            return 500, b'{"error": "stub fault"}'
        if fault == "garbage":
            return 200, b"<html>not json</html>", "text/html"
        if fault == "slow":
            time.sleep(2.0)
        text = "" if fault == "empty" else self.stub.answer(body)
        reply = {
            "object": "chat.completion",
            "model": body.get("model", MODEL_NAME),
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}}],
        }
        return 200, json.dumps(reply).encode()
