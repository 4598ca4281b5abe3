"""The `openai` generator against a chat-completions server started by the test on 127.0.0.1."""

from __future__ import annotations

import base64
import hashlib
import json
import socket
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
from test_cot import FULL, Script, make_episode, read_cot, validator

from annotator.cot.vlm import VlmClient, VlmRequest, parse_answer
from annotator.errors import GeneratorError
from annotator.stages.runner import run_stage
from annotator.workdir import Workdir

MODEL = "Qwen/Qwen2.5-VL-7B-Instruct"


class Server:
    """A tiny OpenAI-compatible server: answers from the prompt and image, records every request."""

    def __init__(self) -> None:
        self.requests: list[dict[str, Any]] = []
        self.headers: list[dict[str, str]] = []
        self.lock = threading.Lock()
        # image sha256 -> how to answer: "malformed", "empty", or an HTTP status to fail with once.
        self.special: dict[str, Any] = {}
        self.fail_first: list[int] = []  # statuses for the first requests, whatever they ask
        self.status: int | None = None  # answer every request with this status
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def do_POST(self) -> None:  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with outer.lock:
                    outer.requests.append(body)
                    outer.headers.append(dict(self.headers))
                    fail = outer.fail_first.pop(0) if outer.fail_first else outer.status
                if self.path != "/v1/chat/completions":
                    return self._send(404, {"error": "not found"})
                if fail:
                    return self._send(fail, {"error": "busy"})
                content = body["messages"][0]["content"]
                url = next(c["image_url"]["url"] for c in content if c["type"] == "image_url")
                prompt = next(c["text"] for c in content if c["type"] == "text")
                head, b64 = url.split(",", 1)
                assert head == "data:image/jpeg;base64"
                img = base64.b64decode(b64)
                assert img[:2] == b"\xff\xd8"  # a JPEG, as logged
                key = hashlib.sha256(img).hexdigest()
                how = outer.special.get(key)
                if how == "malformed":
                    return self._send(200, {"choices": []})
                text = ("Missing: a fish. Please bring a fish." if "missing" in prompt
                        else f"I see objects on the desk ({key[:8]}).")
                if how == "empty":
                    text = "   "
                self._send(200, {"id": "x", "object": "chat.completion", "model": body["model"],
                                 "choices": [{"index": 0, "message": {"role": "assistant", "content": text},
                                              "finish_reason": "stop"}]})

            def _send(self, status: int, obj: Any) -> None:
                data = json.dumps(obj).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server() -> Iterator[Server]:
    s = Server()
    yield s
    s.close()


def openai_episode(root: Path, url: str, scripts: tuple[Script, ...] = FULL,
                   present: tuple[str, ...] = ("egg", "tomato", "fish", "pepper"), **extra: Any) -> Any:
    return make_episode(root, scripts, present, generator="openai",
                        **{"openai.base_url": url, "openai.stride": 30, "openai.backoff_s": 0.01,
                           "openai.concurrency": 3, "openai.api_key_env": "COT_TEST_KEY", **extra})


def head_jpeg_sha(work: Workdir, ep: str, frame: int) -> str:
    t = pq.read_table(work.stage_dir(ep, "ingest") / "streams" / "head.rgb.parquet")
    return hashlib.sha256(t.column("data")[frame].as_py()).hexdigest()


def test_openai_generator_and_cache(server: Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COT_TEST_KEY", "sekret")
    work, cfg, ep = openai_episode(tmp_path, server.url)
    stats = run_stage("cot", ep, cfg, work).stats
    # Keyframes 0, 30, 60, 90 of 100 frames; full feasibility: no feedback prompt.
    assert len(server.requests) == 4 and stats["vlm_requests"] == 4 and stats["vlm_keyframes"] == 4
    assert all(r["model"] == MODEL for r in server.requests)
    assert all(h.get("Authorization") == "Bearer sekret" for h in server.headers)
    table, recs = read_cot(work, ep)
    assert table.column("generator").to_pylist() == ["openai"] * 100 and stats["fallbacks"] == 0
    v = validator()
    for t, r in enumerate(recs):
        v.validate(r)
        key = head_jpeg_sha(work, ep, (t // 30) * 30)
        assert r["scene"] == f"I see objects on the desk ({key[:8]})."
        assert table.column("text")[t].as_py().startswith(f"SCENE: {r['scene']}\nTASK: ")
    # The numeric parts are the annotations', not the VLM's.
    assert recs[0]["future_frame"] == 30 and recs[0]["future_objects"][0]["label"] == "fish"
    assert (tmp_path / "work" / "cache" / "vlm").is_dir()

    before = (work.stage_dir(ep, "cot") / "cot.parquet").read_bytes()
    server.requests.clear()
    stats2 = run_stage("cot", ep, cfg, work, force=True).stats
    assert server.requests == [] and stats2["vlm_requests"] == 0 and stats2["vlm_cache_hits"] == 4
    assert (work.stage_dir(ep, "cot") / "cot.parquet").read_bytes() == before


def test_feedback_prompt_only_when_a_target_is_missing(server: Server, tmp_path: Path) -> None:
    scripts = (Script("right", "pepper", 35, 70, 0.022),)
    work, cfg, ep = openai_episode(tmp_path, server.url, scripts, ("egg", "tomato", "pepper"))
    stats = run_stage("cot", ep, cfg, work).stats
    prompts = [next(c["text"] for c in r["messages"][0]["content"] if c["type"] == "text") for r in server.requests]
    assert sum("missing" in p for p in prompts) == 1 and len(prompts) == 5
    assert cfg.cot.instruction in next(p for p in prompts if "missing" in p)
    _, recs = read_cot(work, ep)
    assert all(r["feedback"] == "Missing: a fish. Please bring a fish." for r in recs)
    assert recs[0]["targets_missing"] == ["fish"] and stats["generators"] == {"openai": 100}


@pytest.mark.parametrize("how", ["malformed", "empty"])
def test_bad_answer_falls_back_to_the_template_and_is_counted(server: Server, tmp_path: Path, how: str) -> None:
    work, cfg, ep = openai_episode(tmp_path, server.url)
    server.special[head_jpeg_sha(work, ep, 30)] = how
    stats = run_stage("cot", ep, cfg, work).stats
    table, recs = read_cot(work, ep)
    gens = table.column("generator").to_pylist()
    assert gens == ["openai"] * 30 + ["template"] * 30 + ["openai"] * 40
    assert stats["fallbacks"] == 30 and stats["vlm_malformed"] == 1
    assert stats["generators"] == {"openai": 70, "template": 30}
    assert "desk (" not in recs[45]["scene"] and "fish" in recs[45]["scene"]  # the template's own sentences
    # Not cached: a rerun asks for that keyframe again (and only that one).
    server.requests.clear()
    server.special.clear()
    stats2 = run_stage("cot", ep, cfg, work, force=True).stats
    assert len(server.requests) == 1 and stats2["fallbacks"] == 0


def test_transient_errors_are_retried(server: Server, tmp_path: Path) -> None:
    work, cfg, ep = openai_episode(tmp_path, server.url, **{"openai.concurrency": 1})
    server.fail_first = [503, 429]
    stats = run_stage("cot", ep, cfg, work).stats
    assert stats["vlm_requests"] == 6 and stats["fallbacks"] == 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_server_down_is_a_clear_generator_error(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{_free_port()}/v1"
    work, cfg, ep = openai_episode(tmp_path, url, **{"openai.max_retries": 2})
    with pytest.raises(GeneratorError) as err:
        run_stage("cot", ep, cfg, work)
    msg = str(err.value)
    assert "\n" not in msg and "[cot.openai] base_url" in msg and url in msg and "generator" in msg
    assert str(cfg.source) in msg
    assert not (work.stage_dir(ep, "cot")).exists()  # nothing half-written


def test_http_error_is_not_retried(server: Server, tmp_path: Path) -> None:
    work, cfg, ep = openai_episode(tmp_path, server.url, **{"openai.concurrency": 1})
    server.status = 401
    with pytest.raises(GeneratorError, match="HTTP 401"):
        run_stage("cot", ep, cfg, work)
    assert len(server.requests) == 1


def test_client_dedupes_and_parses(server: Server, tmp_path: Path) -> None:
    from annotator.config import OpenAIConfig

    client = VlmClient(OpenAIConfig(base_url=server.url, backoff_s=0.0), tmp_path / "c")
    req = VlmRequest("describe", b"\xff\xd8 a jpeg's first bytes")
    out = client.answer_all([req, req])
    assert out[0] == out[1] is not None and len(server.requests) == 1
    assert client.answer_all([req]) == [out[0]] and len(server.requests) == 1  # from the disk cache
    assert parse_answer(b"not json") is None
    assert parse_answer(json.dumps({"choices": [{"message": {"content": "FEEDBACK: x"}}]}).encode()) is None
    parts = {"choices": [{"message": {"content": [{"type": "text", "text": " a\n b "}]}}]}
    assert parse_answer(json.dumps(parts).encode()) == "a b"
